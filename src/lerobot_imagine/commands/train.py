"""``lerobot-imagine train``: the online Imagine-RL loop on one task (paper Algorithm 1;
the loop is :class:`lerobot_imagine.rl.online.OnlineTraining`, its options
:class:`~lerobot_imagine.rl.online.OnlineTrainConfig`).

    lerobot-imagine train --task=PressButton --base_policy_path=outputs/base/PressButton \\
        --output_dir=outputs/imagine_rl/PressButton
    # DSRL, same code: the critic without the world model
    lerobot-imagine train --task=PressButton --base_policy_path=outputs/base/PressButton \\
        --use_world_model=false --output_dir=outputs/dsrl/PressButton
    # after a kill, or to add rounds: the same command with --resume=true [--rounds=10]
"""

from __future__ import annotations

import time

import draccus

from lerobot_imagine.rl.online import OnlineTrainConfig, OnlineTraining, success_summary


def main() -> None:
    cfg = draccus.parse(config_class=OnlineTrainConfig)
    if cfg.output_dir.exists() and any(cfg.output_dir.iterdir()) and not cfg.resume:
        raise FileExistsError(f"{cfg.output_dir} already holds a run; pass --resume=true to continue it, "
                              f"or choose another --output_dir.")
    if cfg.resume and not cfg.output_dir.is_dir():
        raise FileNotFoundError(f"No such folder: {cfg.output_dir} (--resume=true expects the --output_dir of "
                                f"an earlier run).")
    start = time.perf_counter()
    loop = OnlineTraining(cfg)
    try:
        rows, results = loop.run_and_evaluate()
    finally:
        loop.env.close()  # a robot rests and disables its motors, also after Ctrl-C or an error
    minutes = (time.perf_counter() - start) / 60
    print(f"{cfg.task}: {len(rows) - 1} round(s), {loop.episodes} episodes, {rows[-1]['steps']} gradient steps in "
          f"{minutes:.1f} min" + success_summary(results) + f"; tables in {loop.out}")


if __name__ == "__main__":
    main()
