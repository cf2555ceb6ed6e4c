"""``lerobot-imagine reproduce``: the paper's experiments in the simulator, phase by phase and
resumable (:mod:`lerobot_imagine.experiments.reproduction` says what each phase does).

    lerobot-imagine reproduce --config_path=configs/reproduce/cpu.json
    # a part only, with the unfinished phases it needs; what a call would do; lost outputs run again
    lerobot-imagine reproduce --config_path=configs/reproduce/cpu.json --only=PressButton/*
    lerobot-imagine reproduce --config_path=configs/reproduce/cpu.json --dry_run=true
    lerobot-imagine reproduce --config_path=configs/reproduce/cpu.json --redo_lost=true
"""

from __future__ import annotations

import draccus

from lerobot_imagine.experiments.reproduction import ReproduceConfig, ReproductionRefused, reproduce


def main() -> None:
    cfg = draccus.parse(config_class=ReproduceConfig)
    try:
        print(reproduce(cfg))
    except ReproductionRefused as exc:
        raise SystemExit(f"reproduce: {exc}") from None


if __name__ == "__main__":
    main()
