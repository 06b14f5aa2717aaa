#!/usr/bin/env bash
# Issue 32: DAgger from v2v-fcfs without a road side (150 veh/h/lane, obs=v2v, team reward with
# alpha_collision 200), then each network on 30 development episodes (seeds 1000-1029, cold).
# Keeps each run's init.json (every round's agreement, missed brakes, collisions) and config, and
# the evaluation without its series, under OUT/<run>/. Runs live in runs/self-coordination/.
# Usage: scripts/self-coordination-dagger.sh [OUT]   (default results/self-coordination/dagger)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/self-coordination/dagger}
SETTING=(--density 150 --set obs=v2v --set road_side=none --set reward=team --set alpha_collision=200)
dagger() {  # NAME DEMOS ROUNDS EPISODES UPDATES
  local name=$1 run=runs/self-coordination/$1
  [ -f "$run/checkpoints/init/meta.json" ] || .venv/bin/cav-train --init-from v2v-fcfs \
    --init-episodes "$2" --dagger v2v-fcfs --dagger-rounds "$3" --dagger-episodes "$4" \
    --init-updates "$5" --steps 400 --workers 1 --eval-every 0 --eval-episodes 2 "${SETTING[@]}" \
    --out "$run" --overwrite
  mkdir -p "$OUT/$name"
  cp "$run/init.json" "$run/config.json" "$OUT/$name/"
  [ -f "$OUT/$name/dev-eval.json" ] || .venv/bin/cav-eval --policy "$run/checkpoints/init" \
    --episodes 30 --seed 1000 "${SETTING[@]}" --json "$OUT/$name/dev-eval.json"
  .venv/bin/python - "$OUT/$name/dev-eval.json" <<'PY'
import json, sys
path = sys.argv[1]
doc = json.loads(open(path).read())
for e in doc["episodes"]:
    e.pop("speed_series", None)
    e.pop("fuel_series", None)
for key in ("speed_series", "fuel_series"):
    doc.pop(key, None)
open(path, "w").write(json.dumps(doc, indent=1))
PY
}
dagger dagger-rule-150-td001 64 3 32 1000
dagger dagger-rule-150-big 256 4 128 1500
