#!/usr/bin/env bash
# The main job: the intersection environment on the default scenario (150 veh/h/lane) with the
# baseline policies, a few seeded episodes each; prints the metrics tables and writes JSON, PNG
# and SUMO's own XML outputs under out/demo/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
episodes="${EPISODES:-3}"
for policy in sumo keep random; do
  .venv/bin/cav-eval --policy "$policy" --density 150 --episodes "$episodes" --seed 1000 \
    --json "out/demo/eval_$policy.json" --plot "out/demo/eval_$policy.png" \
    --sumo-output "out/demo/sumo_$policy"
  echo
done
.venv/bin/cav-scenario --out out/demo/scenario
