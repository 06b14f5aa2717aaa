#!/usr/bin/env bash
# The main job: the decentralised ROS 2 stack (SUMO bridge + 8 CAV node processes + recorder) on
# the default scenario (150 veh/h/lane, warm start: 30 s of traffic first) for a few episodes.
# Prints the metrics table, records a rosbag2 bag, writes JSON and a PNG (speed and fuel over
# time, a top-down snapshot), then runs the references (sumo, signal, accelerate, overpass) in
# process on the same seeds and prints them beside the ROS run (cav-compare --add). The bag opens
# in Foxglove (its road, vehicle markers and metrics are recorded; layout: viz/foxglove_layout.json)
# and its first episode is animated into out/demo/episode0.gif (with its busiest frame as a PNG).
# Everything goes under out/demo/. The policy is the shipped checkpoint (--policy default); see its
# README.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
episodes="${EPISODES:-3}"
policy="${POLICY:-default}"
stamp="$(date +%Y%m%d-%H%M%S)"
mkdir -p out/demo
.venv/bin/cav-launch --policy "$policy" --density 150 --episodes "$episodes" --seed 2000000 \
  --set warmup_steps=300 \
  --record "out/demo/bag-$stamp" --json out/demo/ros_stack.json --plot out/demo/ros_stack.png \
  --sumo-output out/demo/sumo --run-dir "out/demo/run-$stamp"
echo
.venv/bin/cav-bag info "out/demo/bag-$stamp"
.venv/bin/cav-bag render "out/demo/bag-$stamp" --episode 0 --out out/demo/episode0.gif \
  --still out/demo/episode0.png
echo "open out/demo/bag-$stamp in Foxglove (Open local file: its .mcap) with the layout" \
  "viz/foxglove_layout.json"
echo
.venv/bin/cav-compare --policies sumo,signal,accelerate,overpass --densities 150 \
  --protocols warm --episodes "$episodes" --seed 2000000 --add "ros-$policy=out/demo/ros_stack.json" \
  --verdict "ros-$policy" --out out/demo/compare 2>/dev/null
echo
.venv/bin/cav-scenario --out out/demo/scenario
