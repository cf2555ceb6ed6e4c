#!/usr/bin/env bash
# The main job: set up if needed, then run the scripted expert on a task and write
# a contact sheet of the three cameras and a torque plot under outputs/demo/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/lerobot-imagine demo "$@"
