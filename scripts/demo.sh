#!/usr/bin/env bash
# The demo: set up if needed, then run the scripted expert on a task and write a
# contact sheet of the three cameras, a torque plot and the camera video under outputs/demo/.
# Extra arguments pick the task, episode or expert noise, e.g. --task=PegInHole --seed=3 --noise=1.0.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/lerobot-imagine demo "$@"
