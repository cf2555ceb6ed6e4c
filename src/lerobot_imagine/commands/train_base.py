"""``lerobot-imagine train-base``: the CPU default base policy (``flow_base``), trained with
``lerobot-train`` on each task's demonstrations and evaluated with ``lerobot-eval``
(:mod:`lerobot_imagine.frozen_bases.training`).

    lerobot-imagine record-demos --episodes=100 --root=data/demos --image_height=64 --image_width=64 --video=false
    lerobot-imagine train-base --demos=data/demos --output_dir=outputs/base
"""

from __future__ import annotations

import draccus

from lerobot_imagine.frozen_bases.training import TrainBaseConfig, train_bases


def main() -> None:
    print(train_bases(draccus.parse(config_class=TrainBaseConfig)))


if __name__ == "__main__":
    main()
