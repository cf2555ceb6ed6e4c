"""``lerobot-imagine steerability``: how much can noise alone change a frozen base's outcome?

The options are :class:`~lerobot_imagine.analysis.steerability.SteerabilityConfig`'s; the noise
sources and what is measured are documented in :mod:`lerobot_imagine.analysis.steerability`.

    lerobot-imagine steerability --base_policy_path=outputs/base/PressButton --task=PressButton \\
        --states=20 --noises_per_state=8 --seed=1000 --output_dir=outputs/steerability/PressButton
"""

from __future__ import annotations

import draccus

from lerobot_imagine.analysis.steerability import SteerabilityConfig, run_episodes, summarize, write_outputs
from lerobot_imagine.frozen_bases import load_frozen_base


def main() -> None:
    cfg = draccus.parse(config_class=SteerabilityConfig)
    cfg.task = cfg.task.removesuffix("-v0")
    base = load_frozen_base(cfg.base_policy_path, device=cfg.device)
    outcomes = run_episodes(cfg, base)
    rows = summarize(outcomes, cfg.sources, cfg.noises_per_state)
    print("\n" + write_outputs(cfg, outcomes, rows))
    parts = [f"{r['label']} {100 * r['success_rate']:.0f} % (ceiling {100 * r['states_solved']:.0f} %)" for r in rows]
    print(f"{cfg.task} steerability over {cfg.states} start states × {cfg.noises_per_state} noises: "
          + ", ".join(parts) + f"; tables and figure in {cfg.output_dir}")


if __name__ == "__main__":
    main()
