"""Steerability and the branch test in the real simulator with a real (tiny, random) base:
the sim's snapshot and restore, the per-source numbers against a direct recomputation, a
branch test whose oracle critic must pick the best branch, the imagine_rl critic adapter,
and both console scripts."""

import csv
import subprocess
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from support import tiny_parts
from support.console import BIN
from support.console import ENV as CONSOLE_ENV

from lerobot_imagine.analysis.branching import (
    BranchTestConfig,
    ImagineRLCritic,
    auc,
    candidate_effect,
    run_branch_test,
    spearman,
)
from lerobot_imagine.analysis.branching import summarize as summarize_branches
from lerobot_imagine.analysis.steerability import (
    EpisodeOutcome,
    NoiseSource,
    SteerabilityConfig,
    run_episodes,
    summarize,
)
from lerobot_imagine.confidence_intervals import wilson_interval
from lerobot_imagine.frozen_bases import load_frozen_base, make_noise_parameterization
from lerobot_imagine.rl.collect import collect_episode, env_observation_to_batch, make_sim

ENV = dict(CONSOLE_ENV, OMP_NUM_THREADS="1")
SIZE = 32


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """A tiny base decodes fastest on one thread (many times faster on busy shared cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    """A random flow_base whose chunks spread 0.6 rad around the home pose: N(0, I) noise
    often makes it hit something hard enough to end the episode, 0.5·N(0, I) rarely, so
    outcomes depend on the noise."""
    work = tmp_path_factory.mktemp("steerability")
    tiny_parts.save_tiny_flow_base(work / "base", SIZE, action_std=0.6)
    base = load_frozen_base(work / "base")
    save_critic(work / "dsrl", base, None)
    return work, base


def observations_equal(a: dict, b: dict) -> bool:
    return (all(np.array_equal(a["pixels"][c], b["pixels"][c]) for c in a["pixels"])
            and np.array_equal(a["agent_pos"], b["agent_pos"]) and np.array_equal(a["torque"], b["torque"]))


def test_restoring_a_snapshot_replays_the_same_trajectory_bit_for_bit():
    env = gym.make("piper/PressButton-v0", observation_height=SIZE, observation_width=SIZE)
    piper = env.unwrapped
    env.reset(seed=5)
    expert = piper.make_expert(seed=5)
    while not piper.task.latched["left"]:  # the left button latches mid-episode
        env.step(expert())
    snapshot = piper.snapshot()
    spring, colour = piper.model.qpos_spring.copy(), piper.model.geom_rgba.copy()
    actions, followed = [], []
    for _ in range(300):
        actions.append(expert())
        observation, _, terminated, _, info = env.step(actions[-1])
        followed.append((observation, info))
        if terminated:
            break
    assert followed[-1][1]["is_success"]  # the right button latched too: task state changed

    # The same env, and a fresh one reset to another seed first: both replay it exactly.
    other = gym.make("piper/PressButton-v0", observation_height=SIZE, observation_width=SIZE).unwrapped
    other.reset(seed=6)
    for target in (piper, other):
        target.restore(snapshot)
        assert target.task.latched == {"left": True, "right": False}
        assert np.array_equal(target.model.qpos_spring, spring) and np.array_equal(target.model.geom_rgba, colour)
        for action, (observation, info) in zip(actions, followed, strict=True):
            replayed, _, _, _, replayed_info = target.step(action)
            assert observations_equal(replayed, observation) and replayed_info == info

    socket = gym.make("piper/SocketPlugIn-v0", observation_height=SIZE, observation_width=SIZE).unwrapped
    with pytest.raises(ValueError, match="another task"):
        socket.restore(snapshot)


def test_noise_sources_parse_and_refuse_malformed_specs():
    assert [NoiseSource.parse(s).label for s in ("normal", "scaled:0.5", "tanh:1.5", "knots:4", "zero")] == [
        "N(0, I)", "0.5·N(0, I)", "1.5·tanh(N(0, I))", "4 knots", "zero noise"]
    assert NoiseSource.parse("knots:4").spec == "knots:4" and NoiseSource.parse("zero").deterministic
    g = torch.Generator().manual_seed(0)
    assert NoiseSource.parse("tanh:1.5").sample((1000,), g).abs().max() <= 1.5
    for bad, message in (("gauss", "Unknown noise source"), ("scaled", "scaled:<number>"),
                         ("zero:1", "written zero"), ("scaled:x", "not a number"), ("knots:2.5", "whole number")):
        with pytest.raises(ValueError, match=message):
            NoiseSource.parse(bad)


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 3.8416 / 13.8416))
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    low, high = wilson_interval(20, 20)
    assert high == 1.0 and low == pytest.approx(1 - 3.8416 / 23.8416)
    with pytest.raises(ValueError, match="3 successes of 2"):
        wilson_interval(3, 2)


def test_summary_counts_states_some_noise_solves_and_the_per_state_histogram():
    successes = {("normal", 0): [1, 0, 0, 1], ("normal", 1): [0, 0, 0, 0], ("normal", 2): [1, 1, 1, 1],
                 ("zero", 0): [1], ("zero", 1): [0], ("zero", 2): [0]}
    outcomes = [EpisodeOutcome(noise, seed, k, bool(s), False, 5.0 if s else -30.0, 10)
                for (noise, seed), results in successes.items() for k, s in enumerate(results)]
    normal, zero = summarize(outcomes, [NoiseSource("normal"), NoiseSource("zero")], noises_per_state=4)
    assert (normal["successes"], normal["episodes"]) == (6, 12)
    assert (normal["ci_low"], normal["ci_high"]) == pytest.approx(wilson_interval(6, 12))
    assert normal["states_solved"] == pytest.approx(2 / 3) and normal["states_always_solved"] == pytest.approx(1 / 3)
    assert normal["histogram"] == [1, 0, 1, 0, 1] and normal["mean_return"] == pytest.approx((6 * 5 - 6 * 30) / 12)
    # One episode per state stands for all K of a deterministic source.
    assert (zero["successes"], zero["episodes"], zero["histogram"]) == (1, 3, [2, 0, 0, 0, 1])


def test_steerability_episodes_match_a_direct_recomputation(parts, tmp_path):
    _, base = parts
    cfg = SteerabilityConfig(states=2, seed=1000, noises_per_state=2, noises=["normal", "scaled:0.5", "knots:3", "zero"],
                             image_size=SIZE, episode_length=15, output_dir=tmp_path)
    outcomes = run_episodes(cfg, base)
    assert [(o.noise, o.state_seed, o.draw) for o in outcomes] == [
        (n, s, k) for n in ("normal", "scaled:0.5", "knots:3") for s in (1000, 1001) for k in (0, 1)] + [
        ("zero", 1000, 0), ("zero", 1001, 0)]

    # Episode k of state s: collect_episode with the draws of the generator seeded s · 10⁴ + k.
    env = make_sim("PressButton", SIZE, 15)
    full, knots = make_noise_parameterization("full_chunk", 30, 14), make_noise_parameterization("knots", 30, 14, 3)
    draws = {"normal": (full, lambda g: torch.randn(1, 30, 14, generator=g)),
             "scaled:0.5": (full, lambda g: 0.5 * torch.randn(1, 30, 14, generator=g)),
             "knots:3": (knots, lambda g: torch.randn(1, 3, 14, generator=g)),
             "zero": (full, lambda g: torch.zeros(1, 30, 14))}
    for o in outcomes:
        noise, draw = draws[o.noise]
        generator = torch.Generator().manual_seed(o.state_seed * 10_000 + o.draw)
        episode = collect_episode(env, base, noise, lambda batch, draws, d=draw, g=generator: d(g), o.state_seed)
        assert (o.success, o.severe_failure, o.episode_return, o.steps, o.progress) == (
            episode.success, episode.severe_failure, episode.episode_return, len(episode.frames),
            episode.progress), o
        assert set(o.progress) == {"left_button_mm", "left_latched", "right_button_mm", "right_latched"}
    assert len({(o.severe_failure, o.steps) for o in outcomes}) > 1  # the noise changed some outcomes

    rows = summarize(outcomes, cfg.sources, cfg.noises_per_state)
    for row in rows:
        mine = [o for o in outcomes if o.noise == row["noise"]]
        assert row["mean_return"] == pytest.approx(np.mean([o.episode_return for o in mine]))
        assert row["severe_failures"] == sum(o.severe_failure for o in mine)
        assert row["mean_max_left_button_mm"] == pytest.approx(np.mean([o.progress["left_button_mm"] for o in mine]))


def test_branch_test_oracle_critic_picks_the_best_branch_and_its_negation_the_worst(parts, tmp_path):
    _, base = parts
    cfg = BranchTestConfig(states=2, seed=2000, prefix_queries=1, candidates=3, image_size=SIZE, episode_length=30,
                           output_dir=tmp_path)
    # First pass: the outcomes, and the candidates each state decoded.  Everything is
    # seeded, so a second pass decodes the same candidates and rolls out the same branches;
    # its critics know each chunk's return.
    candidates = []

    def remember(observation, chunks, history):
        candidates.append(chunks)
        return torch.zeros(len(chunks))

    first = run_branch_test(cfg, base, {"recorder": remember})
    assert len(first.points) == 2 and all(p.steps_left == 20 for p in first.points)
    assert len(first.points[0].history.frames) == 10
    assert first.success.shape == (2, 3, 1)
    outcome = {chunk.numpy().tobytes(): float(value) for chunks, values in zip(candidates, first.returns, strict=True)
               for chunk, value in zip(chunks, values[:, 0], strict=True)}

    def oracle(observation, chunks, history):
        return torch.tensor([outcome[c.numpy().tobytes()] for c in chunks])

    second = run_branch_test(cfg, base, {"oracle": oracle, "anti-oracle": lambda o, c, h: -oracle(o, c, h)})
    for name in ("success", "severe_failure", "returns", "steps"):
        assert torch.equal(getattr(first, name), getattr(second, name)), name
    assert len(set(second.returns.flatten().tolist())) > 1  # some branches crash, some time out

    mean, best, worst, hindsight = summarize_branches(second.success, second.returns, second.scores)
    assert mean["mean_return"] == pytest.approx(float(second.returns.mean()))
    assert best["mean_return"] == pytest.approx(float(second.returns.max(1).values.mean()))
    assert best["mean_return"] == pytest.approx(hindsight["mean_return"])
    assert worst["mean_return"] == pytest.approx(float(second.returns.min(1).values.mean()))

    assert best["spearman_states"] >= 1
    assert best["spearman"] == pytest.approx(1.0) and worst["spearman"] == pytest.approx(-1.0)


def test_branch_summary_on_known_outcomes():
    success = torch.tensor([[True, False, False], [False, False, False], [True, True, True]])
    returns = torch.tensor([[-5.0, -20.0, -50.0], [-20.0, -20.0, -20.0], [-3.0, -4.0, -5.0]], dtype=torch.float64)
    scores = {"critic": torch.tensor([[0.0, 1.0, -1.0], [0.0, 0.0, 0.0], [3.0, 2.0, 1.0]])}
    mean, picked, hindsight = summarize_branches(success[..., None], returns[..., None], scores)
    assert (mean["successes"], mean["trials"]) == (4, 9)
    # The critic picks branch 1 (fails), 0 (fails), 0 (succeeds).
    assert (picked["successes"], picked["trials"]) == (1, 3)
    assert picked["mean_return"] == pytest.approx((-20 - 20 - 3) / 3)
    assert (hindsight["successes"], hindsight["mean_return"]) == (2, pytest.approx((-5 - 20 - 3) / 3))
    # AUC only where both outcomes occur (state 0: the success scores 0, above -1, below 1).
    assert (picked["auc"], picked["auc_states"]) == (0.5, 1)
    # Spearman over states whose returns differ: state 0 (score ranks 1 2 0, return ranks 2 1 0:
    # ρ = 0.5) and state 2 (ρ = 1).
    assert picked["spearman_states"] == 2 and picked["spearman"] == pytest.approx((0.5 + 1.0) / 2)
    assert auc(torch.tensor([2.0, 1.0]), torch.tensor([True, False])) == 1.0
    assert spearman(torch.ones(3), torch.tensor([1.0, 2.0, 3.0])) == 0.0


def test_branch_summary_with_continuations_scores_hindsight_on_the_left_out_one():
    # One state, K = 2 candidates, M = 3 continuations: candidate 0 succeeds in 2 of 3,
    # candidate 1 in 1 of 3 (its success is the first continuation).
    success = torch.tensor([[[True, True, False], [True, False, False]]])
    returns = torch.tensor([[[-5.0, -6.0, -30.0], [-4.0, -30.0, -30.0]]], dtype=torch.float64)
    scores = {"critic": torch.tensor([[0.0, 1.0]])}
    mean, picked, hindsight = summarize_branches(success, returns, scores)
    assert (mean["successes"], mean["trials"]) == (3, 6)
    assert (picked["successes"], picked["trials"]) == (1, 3) and picked["mean_return"] == pytest.approx(-64 / 3)
    # Left out 0: means over 1, 2 are -18 and -30, so candidate 0, which succeeds; left out 1:
    # -17.5 vs -17, candidate 1, which fails; left out 2: -5.5 vs -17, candidate 0, which fails.
    assert hindsight["picker"] == "best of 2 in hindsight (left-out continuation)"
    assert (hindsight["successes"], hindsight["trials"]) == (1, 3)
    assert hindsight["mean_return"] == pytest.approx((-5 - 30 - 30) / 3)
    # AUC over the state's 6 branches, 3 successes × 3 failures: candidate 0's two successes
    # (score 0) tie its failure and lose to candidate 1's two (0.5 each); candidate 1's success
    # (score 1) beats candidate 0's failure and ties its own two (2): 3 of 9.
    assert picked["auc"] == pytest.approx(1 / 3)
    effect = candidate_effect(success, returns)
    rates = torch.tensor([2 / 3, 1 / 3], dtype=torch.float64)
    assert effect["states"] == 1
    assert effect["success_variance"] == pytest.approx(float(rates.var()))
    assert effect["success_variance_expected"] == pytest.approx(0.5 * 0.5 / 3)
    between = 3 * float(returns[0].mean(1).var())
    assert effect["return_f"] == pytest.approx(between / float(returns[0].var(1).mean()))
    with pytest.raises(ValueError, match="at least 2 continuations"):
        candidate_effect(success[..., :1], returns[..., :1])


def save_critic(folder: Path, base, world_model_folder: Path | None) -> Path:
    from lerobot_imagine.policies.imagine_rl import ImagineRLConfig, ImagineRLPolicy

    torch.manual_seed(2)
    config = tiny_parts.features(ImagineRLConfig(
        device="cpu", push_to_hub=False, image_size=SIZE, num_critics=2, feature_dim=32, attention_width=32,
        attention_heads=2, attention_head_dim=16, head_hidden=32, world_model_embed_dim=32,
        use_world_model=world_model_folder is not None,
        world_model_path=None if world_model_folder is None else str(world_model_folder)), SIZE)
    ImagineRLPolicy(config, base=base).save_pretrained(folder)
    return folder


def save_world_model(folder: Path) -> Path:
    from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

    torch.manual_seed(1)
    config = tiny_parts.features(VTLWMConfig(
        device="cpu", push_to_hub=False, image_size=SIZE, patch_size=16, embed_dim=32, encoder_depth=1,
        encoder_heads=2, predictor_dim=32, predictor_depth=1, predictor_heads=2, action_embed_dim=16), SIZE,
        torque=True)
    VTLWMPolicy(config).save_pretrained(folder)
    return folder


def test_imagine_rl_critic_scores_candidates_with_and_without_the_world_model(parts):
    from lerobot_imagine.policies.imagine_rl import ImagineRLPolicy

    work, base = parts
    env = make_sim("PressButton", SIZE, 12)
    history = collect_episode(env, base, make_noise_parameterization("full_chunk", 30, 14),
                              lambda batch, draws: torch.randn(1, 30, 14), seed=0)
    observation = env_observation_to_batch(history.final_observation, "press", "cpu")
    chunks = base.decode(observation, torch.randn(1, 4, 30, 14))[0]

    dsrl = ImagineRLCritic(str(work / "dsrl"), base)
    assert dsrl.name == "DSRL"
    scores = dsrl(observation, chunks, history)
    policy = ImagineRLPolicy.from_pretrained(work / "dsrl", base=base).eval()
    batch = {k: observation[k].expand(4, -1, -1, -1) for k in policy.config.cameras}
    expected = policy.executed_chunk_value({**batch, "observation.state": observation["observation.state"].expand(4, -1),
                                            "action": chunks})
    torch.testing.assert_close(scores, expected)

    imagine = ImagineRLCritic(str(save_critic(work / "imagine", base, save_world_model(work / "world_model"))), base)
    assert imagine.name == "Imagine-RL"
    inputs = imagine.world_model_inputs(history, chunks)
    assert inputs["wm.history"].shape == (4, 15, 32 + 14) and inputs["wm.executed_future"].shape == (4, 10, 32 + 14)
    # The newest history slot is the branch point's own frame; 12 frames before it, 2 slots are padding.
    now = env_observation_to_batch(history.final_observation, "", "cpu")
    encoded = imagine.world_model.encode_observations({c: now[c] for c in imagine.world_model.cameras},
                                                      now["observation.torque"])
    torch.testing.assert_close(inputs["wm.history"][:, -1], encoded.expand(4, -1))
    assert inputs["wm.history_valid"][0].tolist() == [False] * 2 + [True] * 13
    values = imagine(observation, chunks, history)
    assert values.shape == (4,) and torch.isfinite(values).all() and values.unique().numel() > 1


def test_console_scripts_write_tables_figures_and_a_summary_line(parts):
    work, _ = parts
    out = work / "steerability_run"
    result = subprocess.run([str(BIN / "lerobot-imagine"), "steerability", f"--base_policy_path={work / 'base'}",
                             "--states=2", "--noises_per_state=2", "--noises=[normal,zero]", "--episode_length=10",
                             f"--image_size={SIZE}", f"--output_dir={out}"],
                            capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("PressButton steerability over 2 start states × 2 noises: N(0, I) ") and "ceiling" in last
    with (out / "steerability.csv").open() as f:
        assert [r["noise"] for r in csv.DictReader(f)] == ["normal", "zero"]
    assert "| zero noise |" in (out / "steerability.md").read_text() and (out / "steerability.png").stat().st_size
    assert "| noise | left_button_mm | left_latched |" in (out / "steerability.md").read_text()

    out = work / "branch_run"
    result = subprocess.run([str(BIN / "lerobot-imagine"), "branch-test", f"--base_policy_path={work / 'base'}",
                             f"--critic_paths=[{work / 'dsrl'}]", "--states=1", "--candidates=2", "--prefix_queries=1",
                             "--continuations=2",
                             "--episode_length=20", f"--image_size={SIZE}", f"--output_dir={out}"],
                            capture_output=True, text=True, timeout=600, env=ENV)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    last = result.stdout.strip().splitlines()[-1]
    assert last.startswith("PressButton branch test over 1 held-out states × 2 candidates × 2 continuation(s): "
                           "mean of 2 (random pick) ")
    assert "best of 2 by DSRL" in last and "best of 2 in hindsight (left-out continuation)" in last
    assert "candidate success variance" in last and "returns F = " in last
    with (out / "branch_test_branches.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and "score_DSRL" in rows[0]
    assert [(r["candidate"], r["continuation"]) for r in rows] == [("0", "0"), ("0", "1"), ("1", "0"), ("1", "1")]
    assert rows[0]["score_DSRL"] == rows[1]["score_DSRL"]
    assert (out / "branch_test.md").is_file() and (out / "branch_test.png").stat().st_size
