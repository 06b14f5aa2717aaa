#!/usr/bin/env bash
# The whole test suite: lint (ruff), types (mypy over the packages), unit tests, scenario tests on
# real libsumo and the tests that start real ROS processes. Benchmarks and long training runs are not in it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/setup-venv.sh"
cd "$root"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/python -m pytest -q "$@"
