"""``lerobot-imagine branch-test``: can a critic pick, among K candidate chunks, those that succeed?

The options are :class:`~lerobot_imagine.analysis.branching.BranchTestConfig`'s; the test and
its measures are documented in :mod:`lerobot_imagine.analysis.branching`.

    lerobot-imagine branch-test --base_policy_path=outputs/base/PressButton --task=PressButton \\
        --critic_paths='[outputs/dsrl/PressButton]' --states=20 --candidates=8 --seed=2000 \\
        --output_dir=outputs/branch_test/PressButton
"""

from __future__ import annotations

import draccus

from lerobot_imagine.analysis.branching import (
    BranchTestConfig,
    Critic,
    ImagineRLCritic,
    candidate_effect,
    run_branch_test,
    summarize,
    write_outputs,
)
from lerobot_imagine.frozen_bases import load_frozen_base


def main() -> None:
    cfg = draccus.parse(config_class=BranchTestConfig)
    cfg.task = cfg.task.removesuffix("-v0")
    base = load_frozen_base(cfg.base_policy_path, device=cfg.device)
    critics: dict[str, Critic] = {}
    for path in cfg.critic_paths:
        critic = ImagineRLCritic(path, base, cfg.device)
        critics[critic.name if critic.name not in critics else f"{critic.name} ({path})"] = critic
    results = run_branch_test(cfg, base, critics)
    rows = summarize(results.success, results.returns, results.scores)
    print("\n" + write_outputs(cfg, results, rows))
    random_pick, ceiling = rows[0], rows[-1]
    picks = "".join(f", {r['picker']} {100 * r['success_rate']:.0f} % (AUC {r['auc']:.2f})" for r in rows[1:-1])
    effect = ""
    if cfg.continuations > 1:
        e = candidate_effect(results.success, results.returns)
        effect = (f"; candidate success variance {e['success_variance']:.3f} vs {e['success_variance_expected']:.3f} "
                  f"from continuations alone, returns F = {e['return_f']:.2f}")
    print(f"{cfg.task} branch test over {len(results.points)} held-out states × {cfg.candidates} candidates × "
          f"{cfg.continuations} continuation(s): {random_pick['picker']} {100 * random_pick['success_rate']:.0f} %"
          f"{picks}, {ceiling['picker']} {100 * ceiling['success_rate']:.0f} %{effect}; tables and figure in "
          f"{cfg.output_dir}")


if __name__ == "__main__":
    main()
