#!/usr/bin/env bash
# Issue 32: the decentralised rule v2v-fcfs (no road side) beside accelerate without a road side
# (which collides), accelerate under the zone road side, SUMO's drivers at its priority junction
# and the limit (overpass: no movement meets another), on 100 held-out cold episodes
# (report stream, seeds 2,000,000-2,000,099) at 150 and 300 veh/h/lane.
# Usage: scripts/self-coordination-rules.sh [OUT [KEY=VALUE...]]
#   OUT defaults to results/self-coordination/rules; each KEY=VALUE is a scenario override given
#   to every evaluation (cav-eval --set), e.g. initial_speed=random for the paper's random speeds.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/self-coordination/rules}
shift $(( $# > 0 ? 1 : 0 ))
SETS=()
for assignment in "$@"; do SETS+=(--set "$assignment"); done
mkdir -p "$OUT"
eval_once() {  # NAME DENSITY ARGS...: one evaluation, skipped when its JSON is there
  local name=$1 density=$2
  shift 2
  [ -f "$OUT/$name-$density.json" ] || .venv/bin/cav-eval --density "$density" --episodes 100 \
    "$@" ${SETS[@]+"${SETS[@]}"} --json "$OUT/$name-$density.json"
}
for density in 150 300; do
  eval_once v2v-fcfs-none "$density" --policy v2v-fcfs --set road_side=none
  eval_once accelerate-none "$density" --policy accelerate --set road_side=none
  eval_once accelerate-zones "$density" --policy accelerate
  eval_once sumo-sumo "$density" --policy sumo
  eval_once overpass-limit "$density" --policy overpass
done
.venv/bin/python - "$OUT" <<'PY'
import json, sys
from pathlib import Path
from sim_bridge.stats import mean_ci95, paired_difference
out = Path(sys.argv[1])
for path in out.glob("*.json"):  # what is committed: the records without their series
    doc = json.loads(path.read_text())
    for e in doc["episodes"]:
        e.pop("speed_series", None)
        e.pop("fuel_series", None)
    path.write_text(json.dumps(doc, indent=1))
lines = ["| density | policy | road side | speed m/s | collisions/ep | collisions (100 ep) |",
         "| --- | --- | --- | --- | --- | --- |"]
for density in (150, 300):
    records = {}
    for name in ("v2v-fcfs-none", "accelerate-none", "accelerate-zones", "sumo-sumo",
                 "overpass-limit"):
        doc = json.loads((out / f"{name}-{density}.json").read_text())
        records[name] = doc["episodes"]
        speed = mean_ci95([e["avg_speed_mps"] for e in doc["episodes"]])
        coll = mean_ci95([e["collisions"] for e in doc["episodes"]])
        policy, road_side = name.rsplit("-", 1)
        lines.append(f"| {density} | `{policy}` | {road_side} | {speed[0]:.2f} ± {speed[1]:.2f} | "
                     f"{coll[0]:.2f} ± {coll[1]:.2f} | {sum(e['collisions'] for e in doc['episodes'])} |")
    a = [e["avg_speed_mps"] for e in records["v2v-fcfs-none"]]
    b = [e["avg_speed_mps"] for e in records["accelerate-zones"]]
    d, h = paired_difference(a, b)
    lines.append(f"| {density} | v2v-fcfs - accelerate (zones), paired | | {d:+.2f} ± {h:.2f} "
                 f"({100 * sum(a) / sum(b):.1f} %) | | |")
(out / "table.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
PY
