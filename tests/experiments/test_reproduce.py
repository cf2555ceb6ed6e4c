"""``lerobot-imagine reproduce`` as a user runs it, on shrunken settings: the real console
script from nothing, killed twice and continued, then run again; every table and figure
of the report, and the records that make it."""

import csv
import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import draccus
import pytest
from support.console import BIN, ENV
from support.tiny_presets import RL_PRESET, WM_PRESET

from lerobot_imagine.configs import PRESETS
from lerobot_imagine.experiments.reproduction import ReproduceConfig, Reproduction

TINY = {
    "tasks": ["PressButton"], "output_dir": "out", "results_dir": "results", "demos": 1, "image_size": 32,
    "base_steps": 2, "world_model_preset": "wm.json", "world_model_steps": 2,
    "rl": {"warmup_episodes": 2, "warmup_steps": 2, "rounds": 1, "episodes_per_round": 1, "steps_per_round": 2,
           "batch_size": 4, "episode_length": 20, "preset": "rl.json", "eval_episodes": 0},
    "seeds": 1, "seed_stride": 100, "curve_task": "PressButton", "curve_rounds": 2, "curve_every": 1,
    "eval_episodes": 1, "eval_seed": 5000, "eval_batch_size": 1,
    # The tiny base never succeeds: the noisy expert gives held-out trajectories of both outcomes.
    "heldout_with": "expert", "heldout_per_outcome": 1, "heldout_episodes": 8, "heldout_seed": 6000,
    "decoder_steps": 5, "ablation_tasks": ["PressButton"], "ablations": ["no_torque"], "ablation_seeds": 1,
}
#: The phases of TINY, in the order they run.
PHASES = [
    "PressButton/demos", "PressButton/base/flow_base", "PressButton/eval/flow_base", "PressButton/base/ta_vla",
    "PressButton/eval/ta_vla", "PressButton/warmup/seed0", "PressButton/vtlwm", "PressButton/heldout",
    "PressButton/world_model",
    "PressButton/rl/dsrl/seed0", "PressButton/eval/dsrl/seed0", "PressButton/rl/imagine_rl/seed0",
    "PressButton/eval/imagine_rl/seed0", "PressButton/critic_discrimination/seed0",
    "PressButton/rl/dsrl/seed0/to_round2", "PressButton/curve/dsrl/seed0/round0", "PressButton/curve/dsrl/seed0/round2",
    "PressButton/rl/imagine_rl/seed0/to_round2", "PressButton/curve/imagine_rl/seed0/round0",
    "PressButton/curve/imagine_rl/seed0/round2",
    "PressButton/rl/imagine_rl-no_torque/seed0", "PressButton/eval/imagine_rl-no_torque/seed0",
]


#: The reproduction fixture runs every phase of TINY three times over, beside other test files.
pytestmark = pytest.mark.timeout(1800)


def records(work: Path, results: str = "results") -> dict[str, dict]:
    root = work / results / "phases"
    return {str(p.relative_to(root).with_suffix("")): json.loads(p.read_text()) for p in root.rglob("*.json")}


def command(work: Path, *extra: str) -> list[str]:
    return [str(BIN / "lerobot-imagine"), "reproduce", f"--config_path={work / 'tiny.json'}", *extra]


def kill_when(work: Path, ready, timeout: float = 600) -> int:
    """Start the reproduction, SIGTERM it once ``ready()`` holds, and return its exit code."""
    process = subprocess.Popen(command(work), cwd=work, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    while not ready() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    return process.wait(timeout=120)


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory):
    """Killed after the first base is recorded, killed again while the first RL run trains,
    then run to the end, then once more."""
    work = tmp_path_factory.mktemp("reproduce")
    (work / "rl.json").write_text(json.dumps(RL_PRESET))
    (work / "wm.json").write_text(json.dumps(WM_PRESET))
    (work / "tiny.json").write_text(json.dumps(TINY))
    killed = [kill_when(work, lambda: "PressButton/base/flow_base" in records(work)),
              kill_when(work, lambda: (work / "out" / "PressButton" / "rl" / "dsrl" / "seed0" / "train").exists())]
    before = records(work)
    finish = subprocess.run(command(work), cwd=work, env=ENV, capture_output=True, text=True, timeout=1800)
    after = records(work)
    again = subprocess.run(command(work), cwd=work, env=ENV, capture_output=True, text=True, timeout=600)
    return {"work": work, "killed": killed, "before": before, "finish": finish, "after": after, "again": again}


def test_a_killed_reproduction_continues_and_a_finished_one_redoes_nothing(reproduction):
    assert all(code != 0 for code in reproduction["killed"])
    before, after, finish = reproduction["before"], reproduction["after"], reproduction["finish"]
    assert finish.returncode == 0, finish.stdout[-4000:] + finish.stderr[-4000:]
    assert "PressButton/base/flow_base" in before and len(before) < len(PHASES)
    # Nothing finished before a kill ran again: same records, same finishing times.
    assert all(after[phase] == record for phase, record in before.items())
    assert sorted(after) == sorted(PHASES)
    # The phase killed while it trained counts the time of both calls that worked on it.
    assert after["PressButton/rl/dsrl/seed0"]["calls"] == 2
    assert not list((reproduction["work"] / "results" / "phases").rglob("*.unfinished"))
    started = [line.split("] ", 1)[1].removesuffix(" ...") for line in finish.stdout.splitlines()
               if line.startswith("[") and line.endswith(" ...")]
    assert started == [f"({PHASES.index(p) + 1}/{len(PHASES)}) {p}" for p in PHASES if p not in before]
    again = reproduction["again"]
    assert again.returncode == 0, again.stdout[-4000:] + again.stderr[-4000:]
    assert again.stdout.strip().splitlines()[-1].startswith("reproduce: 0 phase(s) run in ")
    assert f"{len(PHASES)} already finished" in again.stdout
    assert records(reproduction["work"]) == after


def test_every_record_says_what_ran_where_and_how_long(reproduction):
    for phase, record in reproduction["after"].items():
        assert record["phase"] == phase and record["wall_min"] >= 0 and record["calls"] >= 1
        assert len(record["commit"]["id"]) == 40 or record["commit"]["id"] == "unknown"
        assert record["machine"]["cores"] >= 1 and record["machine"]["cpu"]
    results = {phase: r["results"] for phase, r in reproduction["after"].items()}
    assert results["PressButton/demos"] == {"episodes": 1}
    assert results["PressButton/warmup/seed0"]["episodes"] == 2
    held_out = results["PressButton/heldout"]
    assert held_out["successes"] >= 1 and held_out["episodes"] - held_out["successes"] >= 1
    rounds = results["PressButton/rl/imagine_rl/seed0"]["rounds"]
    assert [row["round"] for row in rounds] == [0, 1] and rounds[-1]["steps"] == 4
    # The curve's continuation goes on from the first round, in the same run, to round 2.
    continued = results["PressButton/rl/imagine_rl/seed0/to_round2"]["rounds"]
    assert [row["round"] for row in continued] == [0, 1, 2] and continued[-1]["steps"] == 6
    assert [(row["successes"], row["steps"]) for row in continued[:2]] == [(row["successes"], row["steps"]) for row in rounds]
    for phase in PHASES:
        if "/eval/" in phase or "/curve/" in phase:
            assert results[phase]["episodes"] == 1, phase
    assert set(results["PressButton/critic_discrimination/seed0"]["delta_q"]) == {"DSRL", "Imagine-RL"}


def test_the_report_has_every_table_and_figure(reproduction):
    results = reproduction["work"] / "results"
    for name in ("success.md", "success.csv", "success_curve.md", "world_model.md", "critic_discrimination.md",
                 "ablations.md", "phases.md", "world_model/PressButton/world_model_eval.md",
                 "world_model/PressButton/world_model_horizon.csv", "world_model/PressButton/visual_predictions.csv"):
        assert (results / name).is_file(), name
    for name in ("success_curve.png", "critic_discrimination.png", "world_model/PressButton/torque_PressButton.png",
                 "world_model/PressButton/world_model_horizon_PressButton.png",
                 "world_model/PressButton/visual_predictions_PressButton.png"):
        assert (results / name).stat().st_size > 10_000, name
    with (results / "success.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["method"], r["seed"]) for r in rows) == [
        ("dsrl", "0"), ("flow_base", ""), ("imagine_rl", "0"), ("ta_vla", "")]
    success = (results / "success.md").read_text()
    assert "| PressButton | 0 % (0/1; 0–79) |" in success and "0 % (1 seed: [0/1; 0–79])" in success
    assert "| SocketPlugIn | – | – | – | – |" in success  # not run: shown as missing
    assert "+23.6" in success  # the paper's rise over DSRL beside ours
    assert "| 0 | 0 % (1 seed) | 0 % (1 seed) |" in (results / "success_curve.md").read_text()
    assert "| PressButton | 1 | " in (results / "critic_discrimination.md").read_text()
    assert "0.474, 0.512" in (results / "critic_discrimination.md").read_text()  # the paper's ΔQ
    assert "0.915" in (results / "world_model.md").read_text()  # the paper's visual cosine
    ablations = (results / "ablations.md").read_text()
    assert "| PressButton | 0 % (1 seed: [0/1; 0–79]) | 0 % (1 seed: [0/1; 0–79]) |" in ablations and "no torque branch" in ablations
    assert "no residual confidence" not in ablations  # not run, no column
    assert f"# Finished phases: {len(PHASES)}," in (results / "phases.md").read_text()


def test_a_finished_phase_asked_with_other_settings_is_refused_by_name(reproduction):
    work = reproduction["work"]
    result = subprocess.run(command(work, "--eval_episodes=2", "--only=PressButton/eval/flow_base"), cwd=work,
                            env=ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0
    assert "PressButton/eval/flow_base was finished with other settings" in result.stderr
    assert "eval_episodes: recorded 1, asked 2" in result.stderr
    assert records(work) == reproduction["after"]


def test_a_phase_whose_outputs_are_gone_runs_again_with_every_phase_made_from_them(reproduction, tmp_path):
    """A checkout with the committed records but not every output (a cleaned disk, another
    machine): the VTLWM's run folder is gone when the ablation, which needs it, is still to run."""
    work = tmp_path / "work"
    shutil.copytree(reproduction["work"], work, symlinks=True)
    done = records(work)
    shutil.rmtree(work / "out" / "PressButton" / "vtlwm")
    ablation = ["PressButton/rl/imagine_rl-no_torque/seed0", "PressButton/eval/imagine_rl-no_torque/seed0"]
    for phase in ablation:
        (work / "results" / "phases" / f"{phase}.json").unlink()
    shutil.rmtree(work / "out" / "PressButton" / "rl" / "imagine_rl-no_torque")
    left = {phase: record for phase, record in done.items() if phase not in ablation}
    only = f"--only={ablation[1]}"

    dry = subprocess.run(command(work, only, "--dry_run=true"), cwd=work, env=ENV, capture_output=True, text=True,
                         timeout=300)
    assert dry.returncode == 0, dry.stderr[-4000:]
    assert [line.split(" | ")[1:3] for line in dry.stdout.splitlines() if line.startswith("| ") and "/" in line] == [
        ["PressButton/vtlwm", "lost: runs again with --redo_lost"], [ablation[0], "to run (needed)"],
        [ablation[1], "to run; what it left, made from a lost phase, is set aside with --redo_lost"]]
    assert records(work) == left
    refused = subprocess.run(command(work, only), cwd=work, env=ENV, capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0
    assert "finished phases whose outputs are gone" in refused.stderr
    assert f"PressButton/vtlwm ({work / 'out' / 'PressButton' / 'vtlwm'}" in refused.stderr
    assert f"needed by {ablation[0]}" in refused.stderr and "--redo_lost=true" in refused.stderr
    assert records(work) == left

    redone = subprocess.run(command(work, only, "--redo_lost=true"), cwd=work, env=ENV, capture_output=True,
                            text=True, timeout=900)
    assert redone.returncode == 0, redone.stdout[-4000:] + redone.stderr[-4000:]
    made_from_vtlwm = ["PressButton/world_model", "PressButton/rl/imagine_rl/seed0",
                       "PressButton/eval/imagine_rl/seed0", "PressButton/critic_discrimination/seed0",
                       "PressButton/rl/imagine_rl/seed0/to_round2", "PressButton/curve/imagine_rl/seed0/round0",
                       "PressButton/curve/imagine_rl/seed0/round2"]
    started = [line.split(") ", 1)[1].removesuffix(" ...") for line in redone.stdout.splitlines()
               if line.startswith("[") and line.endswith(" ...")]
    assert started == ["PressButton/vtlwm", *ablation]  # the lost phase, the chosen one and its unfinished need
    after = records(work)
    assert sorted(after) == sorted(set(done) - set(made_from_vtlwm))
    assert after["PressButton/vtlwm"]["finished"] != done["PressButton/vtlwm"]["finished"]
    assert all(after[phase] == record for phase, record in left.items()
               if phase not in made_from_vtlwm and phase != "PressButton/vtlwm")
    # The old records and what their phases wrote are moved aside, not deleted.
    [retired] = list((work / "results" / "retired").iterdir())
    assert records(retired, ".") == {phase: done[phase] for phase in ["PressButton/vtlwm", *made_from_vtlwm]}
    assert (retired / "world_model" / "PressButton" / "world_model_eval.csv").is_file()
    assert not (work / "results" / "world_model" / "PressButton").exists()
    outputs = work / "out" / "retired" / retired.name / "PressButton"
    assert (outputs / "rl" / "imagine_rl" / "seed0" / "train").is_dir()
    assert (outputs / "eval" / "PressButton_eval_imagine_rl-no_torque_seed0" / "eval_info.json").is_file()
    assert not (work / "out" / "PressButton" / "rl" / "imagine_rl" / "seed0").exists()
    with (work / "results" / "success.csv").open() as f:
        assert "imagine_rl" not in {row["method"] for row in csv.DictReader(f)}


def test_who_acts_in_the_held_out_episodes_can_be_named_per_task(tmp_path):
    preset = PRESETS / "reproduce" / "cpu.json"
    cfg = draccus.parse(config_class=ReproduceConfig, args=[f"--config_path={preset}"])
    assert cfg.held_out_with("SocketPlugIn") == "expert" and cfg.held_out_with("PressButton") == "base"
    phases = {p.id: p for p in Reproduction(cfg).phases()}
    assert phases["SocketPlugIn/heldout"].settings["with"] == "expert"
    assert phases["PressButton/heldout"].settings["with"] == "base"
    with pytest.raises(ValueError, match=r"held-out episodes of PegInHole are acted by one of \['base', 'expert'\], "
                                         r"not 'teleop'"):
        ReproduceConfig(heldout_with_per_task={"PegInHole": "teleop"})
    with pytest.raises(ValueError, match=r"Unknown task\(s\) \['Pouring'\]"):
        ReproduceConfig(heldout_with_per_task={"Pouring": "expert"})
