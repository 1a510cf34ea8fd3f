#!/usr/bin/env bash
# Every test, Rust and Python: the tests of
#   cargo test --release --workspace --all-features --no-fail-fast && python/.venv/bin/python -m pytest -q tests/python
# run as two groups side by side once everything is built. The two-host tests
# (bridge/tests/two_hosts.rs, module `two_hosts`: real-time loops at time scale 2 that mostly
# wait) and then pytest run beside the other Rust test binaries, which keep about one of the two
# cores busy. Both groups always run to the end; the exit status is 0 only if both passed. The
# side group's output is printed after the main group's.
#
# Both groups stay in this script's process group, as a plain `cargo test` would: Ctrl-C, or
# a timeout that signals the group, reaches every test process. A stop signal to the script
# alone ends both groups' processes (and theirs), then exits 128 + n.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo_test=(cargo test --release --workspace --all-features)

if ! side_log=$(mktemp "${TMPDIR:-/tmp}/labmate-tests-side.XXXXXX"); then
    echo "run-all: cannot make a file in ${TMPDIR:-/tmp} (TMPDIR) for the side group's output" >&2
    exit 1
fi
main='' side=''

# The processes under the given ones (found in /proc, not with procps, which a minimal Debian
# lacks), deepest first.
descendants() {
    local -A children=()
    local stat line fields pid
    for stat in /proc/[0-9]*/stat; do
        { read -r line <"$stat"; } 2>/dev/null || continue
        # after the command name in parentheses, which may hold spaces: state, ppid, ...
        read -r -a fields <<<"${line##*) }"
        pid=${stat#/proc/}
        children[${fields[1]:-0}]+=" ${pid%/stat}"
    done
    walk() {
        local c
        for c in ${children[$1]:-}; do
            walk "$c"
            echo "$c"
        done
    }
    for pid in "$@"; do
        walk "$pid"
    done
}

# SIGTERM to both groups' processes, then wait for the groups.
end_groups() {
    local pids
    # shellcheck disable=SC2086 # word splitting wanted: empty when no group runs
    pids=$(descendants $main $side)
    # shellcheck disable=SC2086
    [[ -z $main$side ]] || kill -TERM $pids $main $side 2>/dev/null || true
    wait 2>/dev/null || true
}

print_side() {
    echo
    echo "==== two-host tests, then pytest (run beside the above) ===="
    cat "$side_log"
}

stopped() {
    trap - EXIT INT TERM HUP
    end_groups
    print_side
    rm -f "$side_log"
    exit "$1"
}
trap 'rm -f "$side_log"; end_groups' EXIT
trap 'stopped 129' HUP
trap 'stopped 130' INT
trap 'stopped 143' TERM

# Build every test target once, in the foreground (so compile errors show as they come).
"${cargo_test[@]}" --no-run

(
    trap - INT QUIT
    rc=0
    "${cargo_test[@]}" --test two_hosts || rc=$?
    python/.venv/bin/python -m pytest -q tests/python || rc=$?
    exit "$rc"
) </dev/null >"$side_log" 2>&1 &
side=$!
(
    trap - INT QUIT
    exec "${cargo_test[@]}" --no-fail-fast -- --skip two_hosts::
) </dev/null &
main=$!

main_rc=0
wait "$main" || main_rc=$?
side_rc=0
wait "$side" || side_rc=$?
main='' side=''
trap - INT TERM HUP

print_side
rm -f "$side_log"
trap - EXIT

if [[ $main_rc -ne 0 || $side_rc -ne 0 ]]; then
    echo "run-all: FAILED (Rust tests exit $main_rc; two-host tests and pytest exit $side_rc)" >&2
    exit 1
fi
echo "run-all: every test passed"
