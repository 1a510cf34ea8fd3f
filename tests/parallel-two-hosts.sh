#!/usr/bin/env bash
# Runs the `cargo test ...` command it is given with the two-host tests beside the other test
# binaries: the README's test command is
#   ./tests/parallel-two-hosts.sh cargo test --release --workspace --all-features --no-fail-fast
# It builds every test target first (the command with --no-run), then runs two groups side by
# side: the command with `--test two_hosts` (bridge/tests/two_hosts.rs, module `two_hosts`:
# real-time loops at time scale 2 that mostly wait, about 130 s), and the command with
# `-- --skip two_hosts::` (every other test binary, one after another, about one core busy).
# Both groups run to the end; exit 0 only if both passed. The two-host group's output is
# printed after the other's.
#
# Both groups stay in this script's process group, as a plain `cargo test` would: Ctrl-C, or
# a timeout that signals the group, reaches every test process. A stop signal to the script
# alone ends both groups' processes (and theirs), then exits 128 + n.
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ ${1:-} != cargo || ${2:-} != test ]]; then
    echo "usage: $0 cargo test [cargo options, no --]" >&2
    exit 2
fi
for arg in "$@"; do
    if [[ $arg == -- ]]; then
        echo "$0: no '--' (test binary arguments): the groups add their own" >&2
        exit 2
    fi
done
cargo_test=("$@")

if ! side_log=$(mktemp "${TMPDIR:-/tmp}/labmate-tests-side.XXXXXX"); then
    echo "$0: cannot make a file in ${TMPDIR:-/tmp} (TMPDIR) for the two-host group's output" >&2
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
    echo "==== the two-host tests (run beside the above) ===="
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
    exec "${cargo_test[@]}" --test two_hosts
) </dev/null >"$side_log" 2>&1 &
side=$!
(
    trap - INT QUIT
    exec "${cargo_test[@]}" -- --skip two_hosts::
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
    echo "$0: FAILED (the other tests exit $main_rc; the two-host tests exit $side_rc)" >&2
    exit 1
fi
echo "$0: both groups passed"
