"""``lerobot-imagine critic-discrimination``: do the action critics tell success from failure?

The options are :class:`~lerobot_imagine.analysis.critic_discrimination.CriticDiscriminationConfig`'s;
the analysis (ΔQ of the standardized final-step values) is documented in
:mod:`lerobot_imagine.analysis.critic_discrimination`.

    lerobot-imagine critic-discrimination --tasks='[PressButton]' \\
        --imagine_rl=outputs/imagine_rl/{task} --dsrl=outputs/dsrl/{task} --held_out=outputs/held_out/{task}
"""

from __future__ import annotations

import csv

import draccus

from lerobot_imagine.analysis.critic_discrimination import CRITICS, CriticDiscriminationConfig, analyse_task, plot


def main() -> None:
    cfg = draccus.parse(config_class=CriticDiscriminationConfig)
    results = [analyse_task(cfg, task.removesuffix("-v0")) for task in cfg.tasks]
    cfg.output_dir.mkdir(parents=True, exist_ok=True)
    lines = ["| task | successful / failed | ΔQ DSRL | ΔQ Imagine-RL |", "|---|---|---|---|"]
    lines += [f"| {r['task']} | {r['successes']} / {r['failures']} | {r['DSRL']:.3f} | {r['Imagine-RL']:.3f} |"
              for r in results]
    mean = {name: sum(r[name] for r in results) / len(results) for name in CRITICS}
    lines.append(f"| mean | | {mean['DSRL']:.3f} | {mean['Imagine-RL']:.3f} |")
    (cfg.output_dir / "critic_discrimination.md").write_text("\n".join(lines) + "\n")
    with (cfg.output_dir / "critic_discrimination.csv").open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["task", "successes", "failures", "delta_q_dsrl", "delta_q_imagine_rl"])
        writer.writerows([r["task"], r["successes"], r["failures"], r["DSRL"], r["Imagine-RL"]] for r in results)
    plot(results, cfg.output_dir / "critic_discrimination.png")
    print("\n" + "\n".join(lines))
    print(f"critic discrimination over {len(results)} task(s): mean ΔQ DSRL {mean['DSRL']:.3f}, Imagine-RL "
          f"{mean['Imagine-RL']:.3f}; figure and tables in {cfg.output_dir}")


if __name__ == "__main__":
    main()
