"""The reproduction's report from phase records, with several RL seeds: each method's mean ±
standard deviation across seeds, every seed with its Wilson interval, Imagine-RL's rise over
each method beside the paper's, and the success curve across seeds."""

import csv

import pytest

from lerobot_imagine.experiments.report import write_report

MACHINE = {"cpu": "test CPU", "cores": 2, "threads": 2, "gpu": None, "load_1min": 0.5}


def record(phase: str, successes: int, episodes: int = 50, minute: int = 0) -> dict:
    return {"phase": phase, "settings": {}, "results": {"successes": successes, "episodes": episodes,
                                                        "action_mode": "sample"},
            "wall_min": 2.0, "finished": f"2026-01-01T00:{minute:02d}:00+00:00",
            "commit": {"id": "a" * 40, "dirty": False}, "machine": MACHINE}


@pytest.fixture
def report(tmp_path):
    successes = {"eval/flow_base": 10, "eval/ta_vla": 14,
                 "eval/dsrl/seed0": 12, "eval/dsrl/seed1": 15, "eval/dsrl/seed2": 9,
                 "eval/imagine_rl/seed0": 20, "eval/imagine_rl/seed1": 25, "eval/imagine_rl/seed2": 30,
                 "curve/dsrl/seed0/round2": 11, "curve/dsrl/seed1/round2": 13,
                 "curve/imagine_rl/seed0/round2": 15, "curve/imagine_rl/seed1/round2": 19}
    records = [record(f"PressButton/{phase}", n, minute=i) for i, (phase, n) in enumerate(successes.items())]
    write_report(tmp_path, records, curve_task="PressButton", main_rounds=5, episodes_per_round=10)
    return tmp_path


def test_rl_methods_show_the_mean_and_spread_over_seeds_and_every_seed(report):
    success = (report / "success.md").read_text()
    # DSRL: 24, 30, 18 % → mean 24, sample standard deviation 6; Imagine-RL: 40, 50, 60 %.
    assert ("| PressButton | 20 % (10/50; 11–33) | 28 % (14/50; 17–42) | 24 ± 6 % (3 seeds: [12/50; 14–37], "
            "[15/50; 19–44], [9/50; 10–31]) | 50 ± 10 % (3 seeds: [20/50; 28–54], [25/50; 37–63], [30/50; 46–72]) |"
            ) in success
    # Imagine-RL's rise over each method, ours beside the paper's.
    assert "| base (flow_base) | 1 | +30.0 | +60.0 |" in success
    assert "| TA-VLA-style base | 1 | +22.0 | +60.0 |" in success
    assert "| DSRL | 1 | +26.0 | +23.6 |" in success
    with (report / "success.csv").open() as f:
        rows = {(r["method"], r["seed"]): r for r in csv.DictReader(f)}
    assert len(rows) == 8
    assert rows[("imagine_rl", "2")]["success_rate"] == "0.6" and rows[("imagine_rl", "2")]["action_mode"] == "sample"
    assert float(rows[("dsrl", "1")]["wilson_low"]) == pytest.approx(0.1910, abs=1e-4)
    assert float(rows[("dsrl", "1")]["wilson_high"]) == pytest.approx(0.4375, abs=1e-4)


def test_the_curve_pools_seeds_per_round_and_ends_at_the_main_evaluation(report):
    curve = (report / "success_curve.md").read_text()
    assert "| 20 | 24 ± 3 % (2 seeds) | 34 ± 6 % (2 seeds) |" in curve
    assert "| 50 | 24 ± 6 % (3 seeds) | 50 ± 10 % (3 seeds) |" in curve
    assert (report / "success_curve.png").stat().st_size > 10_000
    assert "# Finished phases: 12, 0.4 h in all" in (report / "phases.md").read_text()
