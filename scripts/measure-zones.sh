#!/usr/bin/env bash
# The zone road side (the default) beside the box rule (road_side=box) and the limit, on the
# held-out report seeds 2,000,000 and on: the figures of results/zones/. They were measured when
# SUMO's drivers drove every warm-up, and the script keeps that protocol (warmup_driver=sumo) so
# that it reproduces them; scripts/measure-warmup.sh measures both warm-up drivers.
# About 25 minutes on 2 cores. Usage: scripts/measure-zones.sh [OUT]   (default results/zones)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/zones}
BIN=.venv/bin
SEED=2000000
mkdir -p "$OUT/box"
box_eval() {  # policy density episodes json [extra cav-eval args]
  local policy=$1 density=$2 episodes=$3 json=$4
  shift 4
  "$BIN/cav-eval" --policy "$policy" --density "$density" --episodes "$episodes" --seed "$SEED" \
    --set road_side=box --set warmup_driver=sumo "$@" --json "$json" > /dev/null
}
# 100 warm episodes (30 s of SUMO-driven traffic first) of 20 s each, per density.
for density in 150 300; do
  for policy in accelerate default; do
    box_eval "$policy" "$density" 100 "$OUT/box/${policy}_${density}.json" --set warmup_steps=300
  done
done
"$BIN/cav-compare" --policies accelerate,default,random,sumo,overpass-sumo,overpass \
  --densities 150,300 --protocols warm --episodes 100 --seed "$SEED" --workers 2 \
  --set warmup_driver=sumo --out "$OUT/warm" \
  --add "accelerate, box rule=$OUT/box/accelerate_150.json" \
  --add "accelerate, box rule=$OUT/box/accelerate_300.json" \
  --add "default, box rule=$OUT/box/default_150.json" \
  --add "default, box rule=$OUT/box/default_300.json"
# What any road side could reach from the warm start's state (no conflicts after the warm-up).
for density in 150 300; do
  "$BIN/python" scripts/warm-state-bound.py --density "$density" --episodes 100 --seed "$SEED" \
    --json "$OUT/bound/warm_${density}.json" 2> /dev/null
done
# One hour of continuous traffic at 300 veh/h/lane, three seeds.
box_eval accelerate 300 3 "$OUT/box/hour_accelerate_300.json" --duration 3600
"$BIN/cav-compare" --policies accelerate,random,default,sumo,overpass --densities 300 \
  --protocols continuous:3600 --episodes 3 --seed "$SEED" --workers 2 --out "$OUT/hour" \
  --set warmup_driver=sumo \
  --add "accelerate, box rule=$OUT/box/hour_accelerate_300.json"
