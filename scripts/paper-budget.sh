#!/usr/bin/env bash
# The paper's three methods at the paper's budget, trained as the paper did (its recipe,
# not the project's cheaper default: batch 64 episodes, one update per 2; no road side, that is
# road_side=none (passed as safety_shield=false by the earlier sessions that trained it); the
# paper's reward and observation, 150 veh/h/lane, cold episodes, 1.5 M steps), then the method
# table on 100 held-out cold episodes, without a road side (the paper's setting) and under the
# zone road side.
# Each run resumes where it stopped (run this again after any interruption); a finished run is
# left as it is. About 60 minutes per QMIX run and 40 for MAPPO on 2 cores, one after another.
# The runs' configurations, metrics, curves and final checkpoints are copied to OUT/runs/.
# Usage: scripts/paper-budget.sh [RUNS] [OUT]   (default runs/paper, results/paper-budget)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${1:-runs/paper}
OUT=${2:-results/paper-budget}
BIN=.venv/bin
BUDGET=1500000
finished() {  # run folder -> true once its last checkpoint holds the whole budget
  "$BIN/python" - "$1" "$BUDGET" <<'EOF'
import json, sys
from pathlib import Path
meta = Path(sys.argv[1]) / "checkpoints" / "last" / "meta.json"
sys.exit(0 if meta.is_file() and json.loads(meta.read_text())["steps"] >= int(sys.argv[2]) else 1)
EOF
}
mkdir -p "$RUNS"
for variant in qmix qmix-original mappo; do
  run=$RUNS/$variant-d150-s0
  if ! finished "$run" && finished "$OUT/runs/$variant-d150-s0"; then
    # A run finished in an earlier session: its committed copy (config, metrics, checkpoints)
    # is all the method table needs.
    rm -rf "$run"
    cp -r "$OUT/runs/$variant-d150-s0" "$run"
  fi
  if finished "$run"; then
    echo "$run: finished"
    continue
  fi
  if [ -f "$run/state/state.json" ]; then
    "$BIN/cav-train" --resume "$run"
  else
    recipe=()
    # --lr-decay-unit budget: the unit of these runs (the default before issue 31)
    [ "$variant" = mappo ] || recipe=(--batch-size 64 --episodes-per-update 2 --lr-decay-unit budget)
    "$BIN/cav-train" --variant "$variant" --density 150 --steps "$BUDGET" --seed 0 \
      --set road_side=none "${recipe[@]}" --out "$run" --overwrite
  fi
done
"$BIN/cav-report" methods --runs "$RUNS" --out "$OUT" --protocol cold --densities 150 \
  --episodes 100
# What is committed of each run: its configuration, figures, curve and final checkpoints.
for variant in qmix qmix-original mappo; do
  run=$RUNS/$variant-d150-s0
  keep=$OUT/runs/$variant-d150-s0
  [ "$(realpath "$run")" = "$(realpath -m "$keep")" ] && continue
  mkdir -p "$keep/checkpoints"
  cp "$run/config.json" "$run/metrics.csv" "$run/learning_curve.png" "$keep/"
  cp -r "$run/checkpoints/best" "$run/checkpoints/last" "$keep/checkpoints/"
done
