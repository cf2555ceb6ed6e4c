"""Frozen, noise-steerable base policies: shrunken π0 / π0.5 built offline, and the
project's flow_base trained with lerobot-train on recorded sim episodes."""

import json

import pytest
import torch
from support.console import BIN, run
from support.tiny_vlas import shrunken_pi0, shrunken_smolvla

from lerobot_imagine.configs import PRESETS
from lerobot_imagine.frozen_bases import (
    FlowBaseNoisePolicy,
    Pi0NoisePolicy,
    Pi05NoisePolicy,
    SmolVLANoisePolicy,
    load_frozen_base,
    make_noise_parameterization,
)

CAMERAS = ("left_wrist", "right_wrist", "top")
POLICY_CLASS = {"pi0": "PI0Policy", "pi05": "PI05Policy", "smolvla": "SmolVLAPolicy"}


def observation(batch=2, size=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = {f"observation.images.{c}": torch.rand(batch, 3, size, size, generator=g) for c in CAMERAS}
    obs["observation.state"] = torch.randn(batch, 14, generator=g)
    obs["task"] = ["press the button"] * batch
    return obs


@pytest.fixture(scope="module", params=["pi0", "pi05", "smolvla"])
def vla(request, tmp_path_factory):
    if request.param == "smolvla":
        return "smolvla", SmolVLANoisePolicy(*shrunken_smolvla(tmp_path_factory.mktemp("smolvlm")))
    adapter = {"pi0": Pi0NoisePolicy, "pi05": Pi05NoisePolicy}[request.param]
    return request.param, adapter(*shrunken_pi0(request.param))


def test_shrunken_vla_is_lerobots_own_model_at_toy_size(vla):
    variant, base = vla
    assert type(base.policy).__name__ == POLICY_CLASS[variant]
    assert sum(p.numel() for p in base.policy.parameters()) < 1_000_000
    assert base.noise_shape == (30, 14) and base.n_action_steps == 10


def test_same_noise_same_chunk_and_matches_lerobot_sampling(vla):
    variant, base = vla
    obs, noise = observation(), torch.randn(2, 30, 14)
    first, second = base.decode(obs, noise), base.decode(obs, noise.clone())
    assert first.shape == (2, 30, 14)
    assert torch.equal(first, second)
    assert not torch.allclose(first, base.decode(obs, torch.randn(2, 30, 14)))
    # LeRobot's own sampling with the same (padded) noise gives the same chunk.
    batch = base.preprocessor(dict(obs))
    padded = torch.cat([noise, base.padding_noise.expand(2, -1, -1)], dim=-1)
    if variant == "smolvla":
        reference = base.postprocessor(base.policy.predict_action_chunk(batch, noise=padded))
        torch.testing.assert_close(first, reference, atol=1e-5, rtol=1e-5)
        return
    images, masks = base.policy._preprocess_images(batch)
    inputs = (images, masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"])
    if variant == "pi0":
        inputs = (*inputs, base.policy.prepare_state(batch))
    reference = base.postprocessor(base.policy.model.sample_actions(*inputs, noise=padded)[..., :14])
    torch.testing.assert_close(first, reference, atol=1e-5, rtol=1e-5)


def test_k_batched_decoding_equals_k_separate_calls_and_encodes_once(vla):
    _, base = vla
    obs, noise = observation(), torch.randn(2, 8, 30, 14)
    calls = []
    model = base.policy.model
    tower = model.vlm_with_expert if hasattr(model, "vlm_with_expert") else model.paligemma_with_expert
    original = tower.embed_image
    tower.embed_image = lambda image: calls.append(image.shape[0]) or original(image)
    try:
        batched = base.decode(obs, noise)
    finally:
        tower.embed_image = original
    assert calls == [2, 2, 2]  # three cameras, each encoded once for the two observations
    separate = torch.stack([base.decode(obs, noise[:, k]) for k in range(8)], dim=1)
    assert batched.shape == (2, 8, 30, 14)
    torch.testing.assert_close(batched, separate, atol=1e-5, rtol=1e-5)


def test_decoding_is_frozen_and_gradient_free(vla):
    _, base = vla
    assert not base.policy.training
    assert not any(p.requires_grad for p in base.policy.parameters())
    noise = torch.randn(2, 30, 14, requires_grad=True)
    chunk = base.decode(observation(), noise)
    assert not chunk.requires_grad


@pytest.mark.parametrize(
    ("noise", "error", "message"),
    [
        (torch.randn(2, 30, 32), ValueError, r"\(2, 30, 14\)"),
        (torch.randn(3, 30, 14), ValueError, r"got \(3, 30, 14\)"),
        (torch.randn(2, 30), ValueError, "must have shape"),
        (torch.zeros(2, 30, 14, dtype=torch.int64), TypeError, "floating-point"),
        (torch.full((2, 30, 14), float("nan")), ValueError, "NaN"),
        ([[0.0] * 14] * 30, TypeError, "torch.Tensor"),
    ],
)
def test_bad_noise_is_a_clear_error(vla, noise, error, message):
    _, base = vla
    with pytest.raises(error, match=message):
        base.decode(observation(), noise)


def test_prefix_features_are_the_frozen_bases_fixed_size_view_of_each_observation(vla):
    _, base = vla
    obs = observation(batch=3)
    features = base.observation_features(obs)
    assert features.shape == (3, base.feature_dim) and torch.isfinite(features).all()
    torch.testing.assert_close(features, base.observation_features(obs))
    assert not torch.allclose(features[0], features[1])  # other images, other features
    single = base.observation_features({k: v[:1] for k, v in obs.items() if k != "task"} | {"task": obs["task"][:1]})
    torch.testing.assert_close(single[0], features[0], atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("name", ["full_chunk", "knots", "repeated_row", "steered_subspace"])
def test_every_noise_parameterization_decodes_to_a_chunk(vla, name):
    _, base = vla
    parameterization = make_noise_parameterization(name, *base.noise_shape)
    w = torch.randn(2, *parameterization.latent_shape)
    chunk = base.decode(observation(), parameterization.to_chunk(w))
    assert chunk.shape == (2, 30, 14) and torch.isfinite(chunk).all()


# ---- flow_base: trained through lerobot-train on recorded episodes -------------------------


@pytest.fixture(scope="module")
def trained_flow_base(tmp_path_factory):
    work = tmp_path_factory.mktemp("flow_base")
    record = run([str(BIN / "lerobot-imagine"), "record", "--robot.task=PressButton",
                  "--robot.image_height=32", "--robot.image_width=32", "--dataset.video=false",
                  "--dataset.repo_id=local/piper", f"--dataset.root={work / 'demos'}",
                  "--dataset.num_episodes=2"], cwd=work)
    assert record.returncode == 0, record.stderr[-3000:]
    train = run([str(BIN / "lerobot-train"), "--policy.type=flow_base", "--policy.device=cpu",
                 "--policy.push_to_hub=false", "--policy.image_size=32", "--dataset.repo_id=local/piper",
                 f"--dataset.root={work / 'demos'}", "--steps=30", "--batch_size=8", "--num_workers=0",
                 "--save_freq=30", "--log_freq=10", "--wandb.enable=false", f"--output_dir={work / 'train'}"],
                cwd=work)
    assert train.returncode == 0, train.stdout[-3000:] + train.stderr[-3000:]
    return work


def test_flow_base_loads_frozen_from_a_training_run_and_decodes(trained_flow_base):
    base = load_frozen_base(trained_flow_base / "train", device="cpu")
    assert isinstance(base, FlowBaseNoisePolicy)
    assert base.noise_shape == (30, 14) and base.n_action_steps == 10
    assert not any(p.requires_grad for p in base.policy.parameters())
    obs = {k: v for k, v in observation(batch=3).items() if k != "task"}
    noise = torch.randn(3, 8, 30, 14)
    batched = base.decode(obs, noise)
    separate = torch.stack([base.decode(obs, noise[:, k]) for k in range(8)], dim=1)
    torch.testing.assert_close(batched, separate, atol=1e-5, rtol=1e-5)
    assert torch.equal(base.decode(obs, noise[:, 0]), base.decode(obs, noise[:, 0]))
    features = base.observation_features(obs)
    assert features.shape == (3, base.feature_dim) == (3, 13 * base.config.dim)
    torch.testing.assert_close(features[1:2], base.observation_features({k: v[1:2] for k, v in obs.items()}))
    # The chunk is unnormalized into robot units: near the recorded joint targets.
    stats = json.loads((trained_flow_base / "demos" / "meta" / "stats.json").read_text())["action"]
    low, high = torch.tensor(stats["min"]), torch.tensor(stats["max"])
    span = high - low + 0.1
    assert ((batched > low - 3 * span) & (batched < high + 3 * span)).float().mean() > 0.9


def test_shrunken_smolvla_saves_and_loads_as_a_frozen_base(tmp_path):
    policy, pre, post = shrunken_smolvla(tmp_path / "smolvlm")
    policy.save_pretrained(tmp_path / "ckpt")
    pre.save_pretrained(tmp_path / "ckpt")
    post.save_pretrained(tmp_path / "ckpt")
    base = load_frozen_base(tmp_path / "ckpt", device="cpu")
    assert isinstance(base, SmolVLANoisePolicy)
    noise = torch.randn(2, 30, 14)
    torch.testing.assert_close(base.decode(observation(), noise), SmolVLANoisePolicy(policy, pre, post).decode(observation(), noise))


def test_unsupported_policy_type_and_missing_checkpoint_are_clear(tmp_path, trained_flow_base):
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_frozen_base(tmp_path)
    config = json.loads((trained_flow_base / "train/checkpoints/last/pretrained_model/config.json").read_text())
    (tmp_path / "act").mkdir()
    (tmp_path / "act" / "config.json").write_text(json.dumps({**config, "type": "act"}))
    with pytest.raises(ValueError, match="cannot be steered"):
        load_frozen_base(tmp_path / "act")


def test_flow_base_runs_in_lerobot_eval(trained_flow_base):
    out = trained_flow_base / "eval"
    result = run([str(BIN / "lerobot-eval"), "--env.type=piper", "--env.task=PressButton-v0",
                  "--env.observation_height=32", "--env.observation_width=32", "--env.episode_length=25",
                  f"--policy.path={trained_flow_base / 'train/checkpoints/last/pretrained_model'}",
                  "--policy.device=cpu", "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={out}"],
                 cwd=trained_flow_base)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    assert len(metrics["successes"]) == 1


def test_train_base_command_trains_evaluates_and_writes_the_success_table(trained_flow_base):
    demos = trained_flow_base / "demos_by_task"
    demos.mkdir(exist_ok=True)
    (demos / "PressButton").symlink_to(trained_flow_base / "demos")
    out = trained_flow_base / "base"
    preset = PRESETS / "flow_base" / "cpu.json"
    result = run([str(BIN / "lerobot-imagine"), "train-base", "--tasks=[PressButton]", f"--demos={demos}",
                  "--repo_prefix=local/piper", f"--output_dir={out}", f"--preset={preset}", "--steps=10",
                  "--eval_episodes=2", "--eval_batch_size=2", "--eval_episode_length=15"],
                 cwd=trained_flow_base)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    checkpoint = out / "PressButton" / "checkpoints" / "last" / "pretrained_model"
    assert (checkpoint / "model.safetensors").is_file()
    # Trained at the demonstrations' 32 × 32, not at the preset's 64 × 64.
    assert json.loads((checkpoint / "config.json").read_text())["image_size"] == 32
    table = (out / "success.md").read_text()
    assert "| PressButton | 0 % | 0 / 2 |" in table  # 15 steps cannot finish the task
    assert "mean success" in result.stdout
    # More steps continue the run from its checkpoint (a killed run too); as many again skip it.
    state = out / "PressButton" / "checkpoints" / "last" / "training_state" / "training_step.json"
    more = ["--tasks=[PressButton]", f"--demos={demos}", "--repo_prefix=local/piper", f"--output_dir={out}",
            f"--preset={preset}", "--steps=14", "--eval_episodes=0"]
    result = run([str(BIN / "lerobot-imagine"), "train-base", *more], cwd=trained_flow_base)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert json.loads(state.read_text())["step"] == 14
    assert "Resum" in (out / "PressButton.train.log").read_text()  # LeRobot's own resume, not a fresh run
    trained = (checkpoint / "model.safetensors").stat().st_mtime_ns
    again = run([str(BIN / "lerobot-imagine"), "train-base", *more], cwd=trained_flow_base)
    assert again.returncode == 0 and "training flow_base" not in again.stdout
    assert json.loads(state.read_text())["step"] == 14 and (checkpoint / "model.safetensors").stat().st_mtime_ns == trained
    # --resume=false trains afresh, the earlier run kept beside it.
    afresh = run([str(BIN / "lerobot-imagine"), "train-base", *more, "--steps=3", "--resume=false"], cwd=trained_flow_base)
    assert afresh.returncode == 0, afresh.stdout[-3000:] + afresh.stderr[-3000:]
    assert json.loads(state.read_text())["step"] == 3 and "Resum" not in (out / "PressButton.train.log").read_text()
    previous = out / "PressButton.previous" / "checkpoints" / "last" / "training_state" / "training_step.json"
    assert json.loads(previous.read_text())["step"] == 14


def test_pi0_fine_tunes_on_recorded_sim_demonstrations_at_toy_size(trained_flow_base):
    """The GPU path (lerobot-train --policy.type=pi0 on our datasets), at toy size: LeRobot's
    π0 loss and processors run on a recorded LeRobotDataset, and an optimizer step moves it."""
    from lerobot.datasets import LeRobotDataset

    policy, pre, post = shrunken_pi0("pi0")
    fps = 30
    dataset = LeRobotDataset("local/piper", root=trained_flow_base / "demos", video_backend="pyav",
                             delta_timestamps={"action": [i / fps for i in range(policy.config.chunk_size)]})
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, shuffle=True)
    batch = pre(next(iter(loader)))
    policy.train()
    optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    before = policy.model.action_out_proj.weight.detach().clone()
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)
    loss.backward()
    optimizer.step()
    assert not torch.equal(before, policy.model.action_out_proj.weight)
    base = Pi0NoisePolicy(policy, pre, post)
    sample = dataset[0]
    frame = {k: v[None] for k, v in sample.items() if k.startswith("observation.") and k != "observation.torque"}
    chunk = base.decode({**frame, "task": [sample["task"]]}, torch.randn(1, 30, 14))
    assert chunk.shape == (1, 30, 14)
