"""``lerobot-imagine eval-world-model``: the paper's world-model analysis on held-out episodes
(:mod:`lerobot_imagine.world_model.analysis` says what it writes,
:mod:`lerobot_imagine.world_model.evaluation` what it compares against which baselines).

    lerobot-imagine eval-world-model --world_model_path=outputs/vtlwm/checkpoints/last/pretrained_model \\
        --heldout=[data/heldout/PressButton] --train=[data/demos/PressButton]
"""

from __future__ import annotations

import logging

import draccus

from lerobot_imagine.world_model.analysis import WorldModelEvalConfig, analyse_world_model


def main() -> None:
    logging.basicConfig(level=logging.WARNING)
    cfg = draccus.parse(config_class=WorldModelEvalConfig)
    try:
        print(analyse_world_model(cfg))
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


if __name__ == "__main__":
    main()
