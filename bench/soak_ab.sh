#!/usr/bin/env bash
# Node soaks back to back, one per argument (each argument: node_soak.py flags), so that options are compared
# in one host state. PAUSE_PATTERN (optional): processes matching it (pgrep -f) are stopped with SIGSTOP for
# the duration and resumed at the end, e.g. PAUSE_PATTERN="python -m rodyn_ros.cli" for a background training.
#   bench/soak_ab.sh "--set inference_process:=false" "--set inference_process:=true"
set -u
cd "$(dirname "$0")/.."
SECONDS_PER_RUN=${SECONDS_PER_RUN:-60}
PAUSED=""
if [ -n "${PAUSE_PATTERN:-}" ]; then
  PAUSED=$(pgrep -f "$PAUSE_PATTERN" | tr '\n' ' ')
  trap '[ -n "$PAUSED" ] && kill -CONT $PAUSED 2>/dev/null' EXIT
  [ -n "$PAUSED" ] && kill -STOP $PAUSED && sleep 3
fi
for flags in "$@"; do
  echo "=== $flags ($(date -u +%H:%M:%S) UTC)"
  # shellcheck disable=SC2086
  .venv/bin/python bench/node_soak.py --seconds "$SECONDS_PER_RUN" $flags 2>&1
done
