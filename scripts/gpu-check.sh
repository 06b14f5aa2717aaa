#!/usr/bin/env bash
# The GPU check: the learner on a CUDA GPU, on a machine with one GPU, its CPU cores,
# Python 3.12 with PyTorch preinstalled, no ROS and no internet. Two steps:
#
#   scripts/gpu-check.sh prepare          here, with the package registry reachable: writes
#                                         gpu-check/wheels (the few wheels training needs, for
#                                         Python $PYVER, default 3.12) and gpu-check/scenarios
#                                         (the scenario files, generated here: the GPU machine
#                                         has no netconvert); about 60 MB, under gpu-check/
#   scripts/gpu-check.sh run [SECONDS]    there, with gpu-check/ carried: the system's
#                                         PyTorch with those wheels it lacks, the CUDA equality
#                                         tests (tests/test_device.py), then one real training
#                                         run of the 1.5 M-step budget with a collector per
#                                         core but one, stopped at SECONDS (default 360) if it
#                                         has not finished, and its steps/s and projected
#                                         minutes (cav-bench train). Output also in
#                                         $OUT/gpu-check.txt when $OUT is set.
#
# DEVICE=cpu runs the same check on the CPU (how the script itself is tested on a machine
# without a GPU); PYTHON picks the interpreter (default python3).
set -euo pipefail
cd "$(dirname "$0")/.."
HERE=gpu-check
WHEELS=(libsumo traci sumolib safetensors numpy pytest pluggy iniconfig packaging pygments
        pytest-timeout)

pinned() {  # the version of each wheel the project's own venv has (what the tests ran with)
  local name
  for name in "${WHEELS[@]}"; do
    .venv/bin/python -c "import importlib.metadata as m; print('$name==' + m.version('$name'))"
  done
}

prepare() {
  local pyver=${PYVER:-3.12}
  rm -rf "$HERE"  # only what the GPU machine needs: it is carried whole
  mkdir -p "$HERE/wheels" "$HERE/scenarios"
  # --no-deps: libsumo would pull SUMO's data package (16 MB) that training never reads.
  .venv/bin/pip download -q --no-deps --only-binary=:all: --python-version "$pyver" \
    --implementation cp --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
    --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64 \
    -d "$HERE/wheels" $(pinned)
  CAV_SCENARIO_CACHE="$PWD/$HERE/scenarios" .venv/bin/python -c "
from sim_bridge.config import EnvConfig
from sim_bridge.scenario import generate
config = EnvConfig()
print(generate(config.scenario, step_length_s=config.step_length_s).folder)"
  du -sh "$HERE"
}

run() {
  local limit=${1:-360} device=${DEVICE:-cuda} py=${PYTHON:-python3}
  local log=${OUT:+$OUT/gpu-check.txt}
  log=${log:-$HERE/gpu-check.txt}
  mkdir -p "$(dirname "$log")"
  {
    echo "== machine: $(nproc) cores, $("$py" --version 2>&1)"
    "$py" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, \
'available', torch.cuda.is_available(), torch.cuda.get_device_name(0) \
if torch.cuda.is_available() else '')"
    # No venv and no pip needed: each wheel the system lacks is unpacked into $HERE/site (these
    # wheels have no install-time steps), which goes on PYTHONPATH behind the repository.
    local site=$HERE/site wanted=() name wheel
    rm -rf "$site"
    mkdir -p "$site"
    for name in "${WHEELS[@]}"; do
      # What the system already has stays (its numpy is the one its PyTorch was built with).
      "$py" -c "import importlib.metadata as m; m.version('$name')" 2>/dev/null && continue
      wanted+=("$name")
      wheel=$(ls "$HERE/wheels/${name//-/_}"-*.whl)
      "$py" -m zipfile -e "$wheel" "$site"
    done
    echo "== unpacked from $HERE/wheels: ${wanted[*]:-nothing}"
    export PYTHONPATH=$PWD:$PWD/$site${PYTHONPATH:+:$PYTHONPATH}
    export CAV_SCENARIO_CACHE=$PWD/$HERE/scenarios
    # libsumo runs without SUMO's data package (not carried: training never reads it).
    export PYTHONWARNINGS="ignore:SUMO_HOME is not set"
    echo "== the device tests (CPU against CUDA where there is one)"
    "$py" -m pytest -q -p no:cacheprovider tests/test_device.py -m "not sumo" || true
    echo "== training: 1.5 M-step budget, $(($(nproc) - 1)) collectors, learner on $device"
    "$py" -m bench.cli train --device "$device" --workers $(($(nproc) - 1)) \
      --steps 1500000 --time-limit "$limit" --keep "$HERE/run"
  } 2>&1 | tee "$log"
}

case ${1:-} in
  prepare) prepare ;;
  run) shift; run "$@" ;;
  *) echo "usage: $0 prepare | run [SECONDS]" >&2; exit 2 ;;
esac
