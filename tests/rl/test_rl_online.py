"""``lerobot-imagine train``, the online loop, as a user runs it: a real console script in a
subprocess, real sim episodes into the replay buffer, the VTLWM and Imagine-RL trained by
``lerobot-train``, ``lerobot-eval`` at the end; then ``--resume`` after more rounds and
after a kill."""

import csv
import json
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from support.console import BIN, ENV
from support.tiny_parts import save_tiny_flow_base
from support.tiny_presets import RL_PRESET, WM_PRESET

from lerobot_imagine.dataset_keys import LATENT
from lerobot_imagine.lerobot_runs import lerobot_eval
from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    work = tmp_path_factory.mktemp("online")
    save_tiny_flow_base(work / "base")
    (work / "rl.json").write_text(json.dumps(RL_PRESET))
    (work / "wm.json").write_text(json.dumps(WM_PRESET))
    return work


def command(parts, out, *extra):
    return [str(BIN / "lerobot-imagine"), "train", "--task=PressButton", f"--base_policy_path={parts / 'base'}",
            f"--output_dir={out}", f"--preset={parts / 'rl.json'}", f"--world_model_preset={parts / 'wm.json'}",
            "--image_size=32", "--episode_length=25", "--batch_size=4", "--eval_batch_size=1", *extra]


def train(parts, out, *extra):
    result = subprocess.run(command(parts, out, *extra), capture_output=True, text=True, timeout=900, env=ENV,
                            cwd=parts)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return result.stdout + result.stderr


def rounds(out):
    with (out / "rounds.csv").open() as f:
        return list(csv.DictReader(f))


def steps(out):
    state = out / "train" / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"]


def seeds(out):
    frames = LeRobotDataset("local/buffer_frames", root=out / "buffer" / "frames")
    table = frames.hf_dataset.select_columns(["episode_index", "episode.seed"])
    return sorted({(int(e), int(torch.as_tensor(s).reshape(-1)[0])) for e, s in zip(table["episode_index"], table["episode.seed"], strict=True)})


def test_online_loop_trains_evaluates_and_resumes_with_more_rounds(parts):
    out = parts / "imagine"
    schedule = ["--warmup_episodes=2", "--warmup_steps=2", "--episodes_per_round=1", "--steps_per_round=2"]
    log = train(parts, out, *schedule, "--rounds=1", "--eval_episodes=1", "--eval_seed=500",
                "--eval_action_modes=[sample,best_of_k]")

    # Warm-up with the base alone, one round with the actor, LeRobot's run folder.
    assert "warm-up: success" in log and "round 1/1: success" in log
    assert "PressButton: 1 round(s), 3 episodes, 4 gradient steps" in log
    # The console is what a person reads: no dataset "Map" bar per saved episode, no tracebacks.
    assert "Map:" not in log and "Traceback" not in log, log[-3000:]
    assert steps(out) == 4
    assert seeds(out) == [(0, 0), (1, 1), (2, 2)]
    assert (out / "world_model" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "buffer" / "world_model_inputs.safetensors").is_file()
    first = rounds(out)
    assert [r["round"] for r in first] == ["0", "1"] and [r["episodes"] for r in first] == ["2", "1"]
    assert [r["steps"] for r in first] == ["2", "4"]
    assert all(float(r["action_critic_loss"]) >= 0 for r in first)
    assert (out / "rounds.png").stat().st_size > 0 and (out / "rounds.md").is_file()
    results = (out / "results.md").read_text()
    assert "| base |" in results and "| Imagine-RL |" in results and "/ 1 |" in results
    # The world-model critic picks among K actor samples under lerobot-eval, from the frames it saw.
    assert "| Imagine-RL (best_of_k) |" in results and "(seeds 500..500)" in results
    assert "'action_mode': 'best_of_k'" in (out / "logs" / "eval_imagine_rl_best_of_k.log").read_text()

    # The checkpoint is an ordinary imagine_rl policy over the frozen base.
    policy = ImagineRLPolicy.from_pretrained(out / "train" / "checkpoints" / "last" / "pretrained_model")
    assert policy.config.use_world_model and Path(policy.config.base_policy_path).is_absolute()
    assert_acts_under_lerobot_eval_after_a_move(parts, out)

    # Without --resume an existing run is refused; with it, one more round is added.
    refused = subprocess.run(command(parts, out, *schedule, "--rounds=1"), capture_output=True, text=True,
                             timeout=900, env=ENV, cwd=parts)
    assert refused.returncode != 0 and "--resume=true" in refused.stderr
    log = train(parts, out, *schedule, "--rounds=2", "--eval_episodes=0", "--resume=true")
    assert "round 2/2: success" in log and "round 2/2 episodes" in log
    assert "warm-up episodes" not in log and "round 1/2 episodes" not in log  # nothing collected twice
    assert steps(out) == 6 and seeds(out) == [(i, i) for i in range(4)]
    again = rounds(out)
    assert len(again) == 3
    for before, after in zip(first, again, strict=False):  # finished phases keep their numbers
        assert (before["successes"], before["mean_return"], before["steps"], before["action_critic_loss"]) == (
            after["successes"], after["mean_return"], after["steps"], after["action_critic_loss"])


def assert_acts_under_lerobot_eval_after_a_move(parts, out):
    """The run and its base copied to a fresh folder act there, with the originals gone."""
    moved = parts / "moved"
    shutil.copytree(parts / "base", moved / "base")
    shutil.copytree(out, moved / out.name, symlinks=True)
    (parts / "base").rename(parts / "base.away")
    try:
        result = lerobot_eval(moved / out.name / "train" / "checkpoints" / "last" / "pretrained_model", "PressButton",
                              32, 1, moved / "eval", moved / "eval.log", episode_length=25)
    finally:
        (parts / "base.away").rename(parts / "base")
        shutil.rmtree(moved)
    assert result["episodes"] == 1


def test_dsrl_loop_resumes_after_a_kill_without_losing_or_repeating_episodes(parts):
    out = parts / "dsrl"
    args = ["--use_world_model=false", "--warmup_episodes=4", "--warmup_steps=2", "--rounds=0", "--eval_episodes=0",
            "--episode_length=60"]
    process = subprocess.Popen(command(parts, out, *args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env=ENV, cwd=parts)
    info = out / "buffer" / "frames" / "meta" / "info.json"
    deadline = time.time() + 600
    while time.time() < deadline and process.poll() is None:
        if info.is_file() and json.loads(info.read_text())["total_episodes"] >= 1:
            break
        time.sleep(0.2)
    process.send_signal(signal.SIGKILL)
    process.wait()

    log = train(parts, out, *args, "--resume=true")
    assert "PressButton: 0 round(s), 4 episodes, 2 gradient steps" in log
    assert seeds(out) == [(i, i) for i in range(4)]
    assert not (out / "world_model").exists()
    assert not (out / "buffer" / "world_model_inputs.safetensors").exists()
    policy = ImagineRLPolicy.from_pretrained(out / "train" / "checkpoints" / "last" / "pretrained_model")
    assert not policy.config.use_world_model


def test_a_run_stopped_after_its_warm_up_and_resumed_repeats_the_unstopped_run(parts):
    """Same seed, same draws: initial weights, the actor's samples in the round, the fresh
    candidates and the batches, whether or not the run stopped at a checkpoint in between."""
    from safetensors.torch import load_file

    schedule = ["--use_world_model=false", "--warmup_episodes=2", "--warmup_steps=2", "--episodes_per_round=1",
                "--steps_per_round=2", "--eval_episodes=0", "--seed=40"]
    train(parts, parts / "unstopped", *schedule, "--rounds=1")
    train(parts, parts / "stopped", *schedule, "--rounds=0")
    train(parts, parts / "stopped", *schedule, "--rounds=1", "--resume=true")

    def weights(run):
        assert steps(parts / run) == 4
        return load_file(str(parts / run / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))

    unstopped, stopped = weights("unstopped"), weights("stopped")
    assert seeds(parts / "stopped") == seeds(parts / "unstopped") == [(0, 40), (1, 41), (2, 42)]
    for key, value in unstopped.items():  # equal up to the float rounding of other batch splits
        torch.testing.assert_close(stopped[key], value, rtol=1e-4, atol=1e-5, msg=key)
    latents = [LeRobotDataset("local/buffer_transitions", root=parts / run / "buffer" / "transitions")
               .hf_dataset.with_format("torch")[LATENT] for run in ("unstopped", "stopped")]
    torch.testing.assert_close(latents[1], latents[0], rtol=1e-4, atol=1e-5)  # the round's actor samples too


def test_critic_discrimination_scores_held_out_trajectories_with_both_critics(parts):
    from lerobot_imagine.analysis.critic_discrimination import delta_q, score, standardized_final_values, trajectories
    from lerobot_imagine.rl.buffer import ReplayBuffer
    from lerobot_imagine.rl.collect import collect_expert_episode, make_sim

    short = ["--warmup_episodes=1", "--warmup_steps=1", "--rounds=0", "--eval_episodes=0", "--episode_length=15"]
    train(parts, parts / "pair_imagine", *short)
    train(parts, parts / "pair_dsrl", *short, "--use_world_model=false")
    # Held out: two successful expert episodes; the command adds failures (the expert timed
    # out after 60 steps) until it has two of each outcome.
    env = make_sim("PressButton", 32)
    held_out = ReplayBuffer.open(parts / "held_out", list(env.unwrapped.cameras), (32, 32, 3), (30, 14), (30, 14))
    for seed in (100_000, 100_001):
        episode = collect_expert_episode(env, seed)
        assert episode.success and episode.queries[-1]["terminal"] and episode.queries[-1]["reward"] == 5.0
        held_out.add(episode, seed, env.unwrapped.task_description)
    held_out.close()

    out = parts / "discrimination"
    result = subprocess.run([str(BIN / "lerobot-imagine"), "critic-discrimination", "--tasks=[PressButton]",
                             f"--imagine_rl={parts / 'pair_imagine'}", f"--dsrl={parts / 'pair_dsrl'}",
                             f"--held_out={parts / 'held_out'}", "--per_outcome=2", "--collect_episodes=5",
                             "--collect_with=expert", "--expert_noise=0", "--episode_length=60",
                             "--image_size=32", f"--output_dir={out}"],
                            capture_output=True, text=True, timeout=900, env=ENV, cwd=parts)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert (out / "critic_discrimination.png").stat().st_size > 0
    with (out / "critic_discrimination.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert (row["task"], row["successes"], row["failures"]) == ("PressButton", "2", "2")

    # The same ΔQ from the critics directly: Q̄ of every executed chunk, standardized per
    # critic, the final query step of each trajectory.
    transitions, rows, success = trajectories(parts / "held_out")
    assert [success[e] for e in sorted(rows)] == [True, True, False, False]  # it stopped at two failures
    assert [len(rows[e]) for e in sorted(rows)][2:] == [6, 6]  # 60 steps: 6 queries
    from safetensors.torch import load_file

    inputs = load_file(str(parts / "held_out" / "world_model_inputs.safetensors"))
    for name, run in (("dsrl", "pair_dsrl"), ("imagine_rl", "pair_imagine")):
        policy = ImagineRLPolicy.from_pretrained(parts / run / "train" / "checkpoints" / "last" / "pretrained_model")
        values = score(policy.eval(), transitions, [r for e in sorted(rows) for r in rows[e]], inputs)
        final = standardized_final_values(list(values.split([len(rows[e]) for e in sorted(rows)])))
        expected = delta_q(final, torch.tensor([True, True, False, False]))
        assert float(row[f"delta_q_{name}"]) == pytest.approx(expected, abs=1e-5)


def test_delta_q_standardizes_over_every_query_step_and_compares_final_steps():
    from lerobot_imagine.analysis.critic_discrimination import delta_q, standardized_final_values

    values = [torch.tensor([0.0, 2.0]), torch.tensor([1.0, 3.0]), torch.tensor([-1.0, -2.0]), torch.tensor([1.0])]
    # All seven values: mean 4/7; population std sqrt(mean(x²) − mean²) = sqrt(20/7 − 16/49).
    mean, std = 4 / 7, (20 / 7 - 16 / 49) ** 0.5
    final = standardized_final_values(values, eps=0.0)
    torch.testing.assert_close(final, (torch.tensor([2.0, 3.0, -2.0, 1.0]) - mean) / std)
    assert delta_q(final, torch.tensor([1, 1, 0, 0])) == pytest.approx((2.5 - (-0.5)) / std)
    with pytest.raises(ValueError, match="both outcomes"):
        delta_q(final, torch.ones(4))


def test_pipeline_runs_every_phase_from_nothing_and_prints_both_success_rates(parts):
    out = parts / "pipeline"
    cmd = [str(BIN / "lerobot-imagine"), "pipeline", f"--output_dir={out}", "--demos=1", "--base_steps=2",
           "--image_size=32", f"--rl.preset={parts / 'rl.json'}", f"--rl.world_model_preset={parts / 'wm.json'}",
           "--rl.warmup_episodes=1", "--rl.warmup_steps=1", "--rl.rounds=1", "--rl.episodes_per_round=1",
           "--rl.steps_per_round=1", "--rl.batch_size=4", "--rl.episode_length=20", "--rl.eval_episodes=1",
           "--rl.eval_batch_size=1"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=ENV, cwd=parts)  # presets from anywhere
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("PressButton pipeline in ") and "success base " in last and "Imagine-RL " in last
    assert "1 Imagine-RL round(s), 2 RL episodes, 2 gradient steps" in last
    demos = LeRobotDataset("local/piper_pressbutton", root=out / "demos" / "PressButton")
    assert demos.num_episodes == 1 and bool(demos.hf_dataset[-1]["episode.success"])
    assert (out / "base" / "PressButton" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "imagine_rl" / "PressButton" / "results.md").is_file()
    # Everything on disk: running it again only evaluates.
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=ENV, cwd=parts)
    assert again.returncode == 0 and "recording" not in again.stdout and "training the base" not in again.stdout


def test_critic_ablations_reach_the_checkpoint_with_both_trainers_and_a_resume_with_others_is_refused(parts):
    """(DSRL's refusal of the ablation flags: tests/test_imagine_rl_critic.py.)"""
    short = ["--warmup_episodes=1", "--warmup_steps=1", "--rounds=0", "--eval_episodes=0", "--episode_length=15"]
    ablated = ["--world_model_modalities=[z]", "--world_model_tokens=history"]

    def saved(out):
        config = json.loads((out / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
        return config["confidence_guidance"], config["world_model_modalities"], config["world_model_tokens"]

    # The fast learner: no torque branch, history tokens only (its tables imagine nothing).
    out = parts / "ablated_fast"
    train(parts, out, *short, *ablated)
    assert saved(out) == (True, ["z"], "history")
    policy = ImagineRLPolicy.from_pretrained(out / "train" / "checkpoints" / "last" / "pretrained_model")
    assert list(policy.action_critic.attention) == ["z"]
    # lerobot-train, given the loop's flags (over the first run's world model): α ≡ 1.
    world_model = out / "world_model" / "checkpoints" / "last" / "pretrained_model"
    train(parts, parts / "ablated_lerobot", *short, "--trainer=lerobot_train", f"--world_model_path={world_model}",
          "--confidence_guidance=false")
    assert saved(parts / "ablated_lerobot") == (False, ["z", "tau"], "history_and_future")

    # A resume whose flags read the world model otherwise is refused, naming both.
    refused = subprocess.run(command(parts, out, *short, "--world_model_tokens=history", "--resume=true"),
                             capture_output=True, text=True, timeout=900, env=ENV, cwd=parts)
    assert refused.returncode != 0
    assert "World-model critics differ" in refused.stderr and "world_model_modalities=[z]," in refused.stderr
    assert "this loop's flags (--confidence_guidance, --world_model_modalities, --world_model_tokens) " \
           "confidence_guidance=true, world_model_modalities=[z,tau], world_model_tokens=history" in refused.stderr
