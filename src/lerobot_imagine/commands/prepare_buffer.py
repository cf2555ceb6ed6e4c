"""``lerobot-imagine prepare-buffer``: the world-model inputs of every transition, once.

What it writes, and how a stale file is known, is documented in
:mod:`lerobot_imagine.rl.prepare`, the library this command runs.

    lerobot-imagine prepare-buffer --buffer=outputs/rl/buffer --world_model_path=outputs/vtlwm
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import draccus

from lerobot_imagine.rl.prepare import load_world_model, open_buffer, prepare_world_model_inputs


@dataclass
class PrepareBufferConfig:
    buffer: Path = Path("outputs/rl/buffer")
    #: The frozen VTLWM; its ``horizon`` is the H_f of the inputs.
    world_model_path: str = "outputs/vtlwm"
    device: str = "cpu"


def main() -> None:
    cfg = draccus.parse(config_class=PrepareBufferConfig)
    open_buffer(cfg.buffer)
    prepare_world_model_inputs(cfg.buffer, load_world_model(cfg.world_model_path, cfg.device))


if __name__ == "__main__":
    main()
