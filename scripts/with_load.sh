#!/usr/bin/env bash
# Run a command with N busy CPU loops beside it (default 2: both cores of these machines), and
# stop them when it ends, however it ends. Used by `make test-load`: a test suite that passes
# only on an idle machine is not done.
#   scripts/with_load.sh [-n N] COMMAND [ARGS...]
set -uo pipefail
n=2
if [ "${1:-}" = "-n" ]; then n=$2; shift 2; fi
[ $# -gt 0 ] || { echo "usage: $0 [-n N] COMMAND [ARGS...]" >&2; exit 2; }
pids=()
stop_load() { for p in "${pids[@]}"; do kill "$p" 2>/dev/null; done; wait "${pids[@]}" 2>/dev/null; }
trap stop_load EXIT
trap 'exit 130' INT TERM
for _ in $(seq "$n"); do
  ( while :; do :; done ) &
  pids+=("$!")
done
echo "with_load: $n busy loops (pids ${pids[*]})" >&2
"$@"
