#!/usr/bin/env bash
# The whole pipeline: set up if needed, then Imagine-RL end to end on PressButton with
# the quick CPU preset (demonstrations, base policy, warm-up buffer, VTLWM, Imagine-RL
# rounds, evaluation); prints the base's and Imagine-RL's success rates at the end.
# Extra arguments override the preset, e.g. --task=PegInHole or --rl.rounds=5.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/lerobot-imagine pipeline --config_path=configs/pipeline/cpu_quick.json "$@"
