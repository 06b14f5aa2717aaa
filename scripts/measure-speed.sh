#!/usr/bin/env bash
# The speed figures of issue 30, as ratios against baselines measured in the same run:
# the environment against raw libsumo and against the subscription ceiling at 150 and 300
# veh/h/lane (cav-bench env, 20 episodes each), and the learner against the GRUCell loop with a
# short real cav-train run, its train_ratio and the projected full run (cav-bench train).
# Run it on an otherwise idle machine: about 6 minutes on 2 cores.
# Usage: scripts/measure-speed.sh [OUT]   (default results/speed)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-results/speed}
BIN=.venv/bin
mkdir -p "$OUT"
"$BIN/cav-bench" env --episodes 20 --density 150,300 | tee "$OUT/bench-env.txt"
"$BIN/cav-bench" train --steps 100000 | tee "$OUT/bench-train.txt"
