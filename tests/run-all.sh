#!/usr/bin/env bash
# Every test, Rust and Python: the tests of
#   cargo test --release --workspace --all-features --no-fail-fast && python/.venv/bin/python -m pytest -q tests/python
# run as two groups side by side once everything is built. The two-host tests
# (bridge/tests/two_hosts.rs, module `two_hosts`: real-time loops at time scale 2 that mostly
# wait) and then pytest run beside the other Rust test binaries, which keep about one of the two
# cores busy. Both groups always run to the end; the exit status is 0 only if both passed. The
# side group's output is printed after the main group's.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo_test=(cargo test --release --workspace --all-features)

# Build every test target once, in the foreground (so compile errors show as they come).
"${cargo_test[@]}" --no-run

side_log=$(mktemp "${TMPDIR:-/tmp}/labmate-tests-side.XXXXXX")
# Each group in a process group of its own (set -m), so that a signal to this script (Ctrl-C,
# a CI timeout) ends both groups, children included, at once.
set -m
(
    rc=0
    "${cargo_test[@]}" --test two_hosts || rc=$?
    python/.venv/bin/python -m pytest -q tests/python || rc=$?
    exit "$rc"
) </dev/null >"$side_log" 2>&1 &
side=$!
"${cargo_test[@]}" --no-fail-fast -- --skip two_hosts:: </dev/null &
main=$!
set +m
end_groups() {
    kill -TERM -- "-$main" "-$side" 2>/dev/null || true
    rm -f "$side_log"
}
trap end_groups EXIT
trap 'end_groups; exit 129' HUP
trap 'end_groups; exit 130' INT
trap 'end_groups; exit 143' TERM

main_rc=0
wait "$main" || main_rc=$?
side_rc=0
wait "$side" || side_rc=$?
trap - EXIT INT TERM HUP

echo
echo "==== two-host tests, then pytest (run beside the above) ===="
cat "$side_log"
rm -f "$side_log"

if [[ $main_rc -ne 0 || $side_rc -ne 0 ]]; then
    echo "run-all: FAILED (Rust tests exit $main_rc; two-host tests and pytest exit $side_rc)" >&2
    exit 1
fi
echo "run-all: every test passed"
