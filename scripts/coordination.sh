#!/usr/bin/env bash
# Issue 23: the coordination runs. QMIX under the zone road side with the team reward over every
# vehicle (reward=team), the V2X observation, warm-started episodes (30 s of traffic first), a
# start from the accelerate rule (--init-from, low exploration after it), the full 1.5 M-step
# budget, at 300 and 150 veh/h/lane, seeds 0-2; in the order the results need them most.
# Each run resumes where it stopped (run this again after any interruption); a finished run is
# left as it is, and one finished in an earlier session is taken from its committed copy.
# What is committed of each run (config, metrics, init.json, curve, best and last checkpoints)
# is copied to OUT/runs/. About 16-20 minutes a run on 2 cores.
# Usage: scripts/coordination.sh [RUNS] [OUT] [NAMES...]
#   (default runs/coordination, results/coordination, every run; a name is qmix-d<D>-s<K>)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/coordination}
OUT=${2:-results/coordination}
shift 2 2>/dev/null || shift $#
BIN=.venv/bin
BUDGET=${BUDGET:-1500000}
NAMES=("$@")
[ ${#NAMES[@]} -gt 0 ] || NAMES=(qmix-d300-s0 qmix-d150-s0 qmix-d300-s1 qmix-d150-s1
                                 qmix-d300-s2 qmix-d150-s2)
finished() {  # run folder -> true once its last checkpoint holds the whole budget
  "$BIN/python" - "$1" "$BUDGET" <<'PY'
import json, sys
from pathlib import Path
meta = Path(sys.argv[1]) / "checkpoints" / "last" / "meta.json"
sys.exit(0 if meta.is_file() and json.loads(meta.read_text())["steps"] >= int(sys.argv[2]) else 1)
PY
}
mkdir -p "$RUNS"
for name in "${NAMES[@]}"; do
  run=$RUNS/$name
  keep=$OUT/runs/$name
  density=${name#qmix-d}; density=${density%%-*}
  seed=${name##*-s}
  if ! finished "$run" && finished "$keep"; then
    rm -rf "$run"
    cp -r "$keep" "$run"
  fi
  if ! finished "$run"; then
    if [ -f "$run/state/state.json" ]; then
      "$BIN/cav-train" --resume "$run"
    else
      "$BIN/cav-train" --variant qmix --density "$density" --steps "$BUDGET" --seed "$seed" \
        --set reward=team --set obs=v2x --set warmup_steps=300 \
        --init-from accelerate --epsilon-start 0.2 --eval-episodes 30 \
        --out "$run" --overwrite
    fi
  fi
  echo "$run: finished"
  if [ "$(realpath "$run")" != "$(realpath -m "$keep")" ]; then
    mkdir -p "$keep/checkpoints"
    cp "$run/config.json" "$run/metrics.csv" "$run/learning_curve.png" "$run/init.json" "$keep/"
    cp -r "$run/checkpoints/best" "$run/checkpoints/last" "$run/checkpoints/init" \
      "$keep/checkpoints/"
  fi
done
