#!/usr/bin/env bash
# The warm protocol with both warm-up drivers side by side, on the held-out report seeds
# 2,000,000 and on: 100 warm episodes (30 s of warm-up, then 20 s scored) per policy and density,
# with the warm-up driven by the policy under the road side being measured (warmup_driver=policy,
# the default) and by SUMO's drivers at its priority junction (warmup_driver=sumo, the earlier
# protocol); the zone road side beside the box rule; and accelerate's 20-minute continuous run on
# the same seeds, which the policy-driven warm episodes should match.
# About 90 minutes on 2 cores. Usage: scripts/measure-warmup.sh [OUT]   (default results/warmup)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/warmup}
BIN=.venv/bin
SEED=2000000
POLICIES=accelerate,default,glide,yield,random,sumo,signal,overpass-sumo,overpass
for driver in policy sumo; do
  mkdir -p "$OUT/$driver/box"
  adds=()
  for density in 150 300; do
    for policy in accelerate default; do
      json="$OUT/$driver/box/${policy}_${density}.json"
      [ -f "$json" ] || "$BIN/cav-eval" --policy "$policy" --density "$density" --episodes 100 \
        --seed "$SEED" --set road_side=box --set warmup_steps=300 \
        --set "warmup_driver=$driver" --json "$json" > /dev/null
      adds+=(--add "$policy, box rule=$json")
    done
  done
  [ -f "$OUT/$driver/results.json" ] || "$BIN/cav-compare" --policies "$POLICIES" \
    --densities 150,300 --protocols warm --episodes 100 --seed "$SEED" --workers 2 \
    --set "warmup_driver=$driver" --out "$OUT/$driver" "${adds[@]}"
done
# accelerate over 20 minutes of continuous traffic (after its 60 s warm-up) on the same seeds.
mkdir -p "$OUT/continuous"
for density in 150 300; do
  json="$OUT/continuous/accelerate_${density}.json"
  [ -f "$json" ] || "$BIN/cav-eval" --policy accelerate --density "$density" --episodes 100 \
    --seed "$SEED" --duration 1200 --json "$json" > /dev/null
done
# The per-step series of the cav-eval files are not kept (55 MB for the continuous runs).
"$BIN/python" - "$OUT" <<'PY'
import json, pathlib, sys
for path in pathlib.Path(sys.argv[1]).glob("*/**/*.json"):
    report = json.loads(path.read_text())
    if "episodes" in report and "groups" not in report:
        for record in report["episodes"]:
            for key in [k for k in record if k.endswith("_series")]:
                del record[key]
        path.write_text(json.dumps(report, indent=1, allow_nan=False))
PY
"$BIN/python" scripts/warmup-table.py "$OUT" > "$OUT/table.md"
cat "$OUT/table.md"
