#!/usr/bin/env bash
# The coordination runs: can a learned policy cross better than first-come-first-served? QMIX
# under the zone road side with the team reward over every vehicle (reward=team), the V2X
# observation, warm-started episodes (30 s of traffic first, driven by SUMO's drivers,
# warmup_driver=sumo, the protocol the committed seed-0 runs were trained under),
# a start from the accelerate rule (--init-from, low exploration after it), the full 1.5 M-step
# budget, at 300 and 150 veh/h/lane, seeds 0-2; in the order the results need them most.
# Ablations (one change each against qmix-d300-s0, same seed): noinit-d300-s0 (no start from the
# rule, exploration from 1.0), paperreward-d300-s0 (reward=paper), paperobs-d300-s0 (obs=paper).
# They run the first ABLATION_STEPS (default 400 k) of a full-budget run: the learning-rate
# schedule is the full budget's (lr_decay_period 7), so they compare step for step with the
# main run's curve.
# Each run resumes where it stopped (run this again after any interruption); a finished run is
# left as it is, and one finished in an earlier session is taken from its committed copy.
# What is committed of each run (config, metrics, init.json, curve, best and last checkpoints)
# is copied to OUT/runs/. About 25-40 minutes a main run on 2 cores (warm episodes simulate
# 500 steps for the 200 they record).
# Usage: scripts/coordination.sh [RUNS] [OUT] [NAMES...]
#   (default runs/coordination, results/coordination, the six main runs)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/coordination}
OUT=${2:-results/coordination}
shift 2 2>/dev/null || shift $#
BIN=.venv/bin
BUDGET=${BUDGET:-1500000}
ABLATION_STEPS=${ABLATION_STEPS:-400000}
NAMES=("$@")
[ ${#NAMES[@]} -gt 0 ] || NAMES=(qmix-d300-s0 qmix-d150-s0 qmix-d300-s1 qmix-d150-s1
                                 qmix-d300-s2 qmix-d150-s2)
finished() {  # run folder, steps -> true once its last checkpoint holds that many steps
  "$BIN/python" - "$1" "$2" <<'PY'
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
  density=${name#*-d}; density=${density%%-*}
  seed=${name##*-s}
  steps=$BUDGET
  warm=(--set warmup_steps=300 --set warmup_driver=sumo)  # the committed seed-0 runs' warm-up
  env=(--set reward=team --set obs=v2x "${warm[@]}")
  start=(--init-from accelerate --epsilon-start 0.2)
  case "$name" in
    qmix-d*) ;;
    noinit-*) start=() ;;
    paperreward-*) env=(--set reward=paper --set obs=v2x "${warm[@]}") ;;
    paperobs-*) env=(--set reward=team --set obs=paper "${warm[@]}") ;;
    *) echo "unknown run name $name" >&2; exit 2 ;;
  esac
  # --lr-decay-unit budget: the unit these runs were trained with (the default before issue 31)
  case "$name" in qmix-d*) schedule=(--lr-decay-unit budget) ;; *) steps=$ABLATION_STEPS
    schedule=(--lr-decay-unit budget --learner-set lr_decay_period=7) ;; esac
  if ! finished "$run" "$steps" && finished "$keep" "$steps"; then
    rm -rf "$run"
    cp -r "$keep" "$run"
  fi
  if ! finished "$run" "$steps"; then
    if [ -f "$run/state/state.json" ]; then
      "$BIN/cav-train" --resume "$run"
    else
      "$BIN/cav-train" --variant qmix --density "$density" --steps "$steps" --seed "$seed" \
        "${env[@]}" "${start[@]}" "${schedule[@]}" --eval-episodes 30 --out "$run" --overwrite
    fi
  fi
  echo "$run: finished"
  if [ "$(realpath "$run")" != "$(realpath -m "$keep")" ]; then
    mkdir -p "$keep/checkpoints"
    cp "$run/config.json" "$run/metrics.csv" "$run/learning_curve.png" "$keep/"
    cp -r "$run/checkpoints/best" "$run/checkpoints/last" "$keep/checkpoints/"
    if [ -f "$run/init.json" ]; then
      cp "$run/init.json" "$keep/"
      cp -r "$run/checkpoints/init" "$keep/checkpoints/"
    fi
  fi
done
