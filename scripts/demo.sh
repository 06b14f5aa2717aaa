#!/usr/bin/env bash
# The main job: the decentralised ROS 2 stack (SUMO bridge + 8 CAV node processes + recorder) on
# the default scenario (150 veh/h/lane) for a few episodes. Prints the metrics table, records a
# rosbag2 bag, writes JSON and a PNG (speed and fuel over time, a top-down snapshot), then runs
# the in-process baselines on the same seeds for comparison. Everything goes under out/demo/.
# The policy is the shipped QMIX checkpoint (policies/qmix-150, --policy default); see its README.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
episodes="${EPISODES:-3}"
policy="${POLICY:-default}"
stamp="$(date +%Y%m%d-%H%M%S)"
mkdir -p out/demo
.venv/bin/cav-launch --policy "$policy" --density 150 --episodes "$episodes" --seed 1000 \
  --record "out/demo/bag-$stamp" --json out/demo/ros_stack.json --plot out/demo/ros_stack.png \
  --sumo-output out/demo/sumo --run-dir "out/demo/run-$stamp"
echo
.venv/bin/cav-bag info "out/demo/bag-$stamp"
echo
for baseline in sumo random; do
  .venv/bin/cav-eval --policy "$baseline" --density 150 --episodes "$episodes" --seed 1000 \
    --json "out/demo/eval_$baseline.json" 2>/dev/null
  echo
done
.venv/bin/cav-scenario --out out/demo/scenario
