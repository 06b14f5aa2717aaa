#!/usr/bin/env bash
# Work through campaign runs in a chosen order, one at a time, resuming each (experiments.campaign
# keeps a finished run under results/<campaign>/runs and never trains it again).
# Usage: scripts/campaign-queue.sh CAMPAIGN:RUN [CAMPAIGN:RUN ...]   (log to stdout)
set -euo pipefail
cd "$(dirname "$0")/.."
for item in "$@"; do
    campaign="${item%%:*}" run="${item#*:}"
    .venv/bin/python -m experiments.campaign "$campaign" --only "$run"
done
