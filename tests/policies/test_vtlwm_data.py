"""VTLWM on real recorded datasets: training batches, frozen latents, evaluation, and the
world-model analysis' parts (the linear one-step baseline, the pixel decoder)."""

import csv

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import make_policy
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.world_model.evaluation import (
    METHODS,
    RIDGE_GRID,
    choose_ridge,
    evaluate,
    fit_linear_predictor,
    linear_rollout,
)
from lerobot_imagine.world_model.pixel_decoder import decode, pixel_mse, train_pixel_decoder

H = 6


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm") / "press"
    record(PiperRecordConfig(
        robot=PiperSimConfig(task="PressButton", image_height=32, image_width=32),
        dataset=PiperDatasetConfig(repo_id="local/wm", root=str(root), num_episodes=2, video=False),
    ))
    return root


def tiny_policy(meta, **overrides) -> VTLWMPolicy:
    cfg = VTLWMConfig(history=H, horizon=4, image_size=32, patch_size=8, embed_dim=32, encoder_depth=1,
                      encoder_heads=2, predictor_dim=32, predictor_depth=1, predictor_heads=2, action_embed_dim=16,
                      sigreg_projections=64, device="cpu", push_to_hub=False, **overrides)
    torch.manual_seed(0)
    return make_policy(cfg, ds_meta=meta)


def test_loss_falls_on_a_recorded_dataset(recorded):
    meta = LeRobotDataset("local/wm", root=recorded).meta
    policy = tiny_policy(meta)
    delta = {key: [i / 30 for i in range(H + 1)] for key in meta.features if key.startswith("observation.")}
    delta["action"] = [i / 30 for i in range(H)]
    dataset = LeRobotDataset("local/wm", root=recorded, delta_timestamps=delta)
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=16, shuffle=True,
                                                  generator=torch.Generator().manual_seed(0))))
    optimizer = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    policy.train()
    losses = []
    for _ in range(30):
        loss, logs = policy(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.6 * losses[0]
    # Torque statistics come from the dataset, as τ̂ = (τ - μ) / σ.
    assert torch.allclose(policy.torque_mean, torch.as_tensor(meta.stats["observation.torque"]["mean"]).float())


def _delta_timestamps(config: VTLWMConfig, meta) -> dict[str, list[float]]:
    delta = {key: [i / meta.fps for i in config.observation_delta_indices]
             for key in meta.features if key.startswith("observation.")}
    return delta | {"action": [i / meta.fps for i in config.action_delta_indices]}


def test_segments_from_the_dataset_train_as_the_windows_they_hold(recorded):
    """A segment LeRobot reads at frame i holds the windows starting at i − W + 1 .. i that are
    in i's episode, and the sequence pass over it gives the window pass's loss over them."""
    meta = LeRobotDataset("local/wm", root=recorded).meta
    window = tiny_policy(meta)
    sequence = tiny_policy(meta, training_pass="sequence", segment_length=H + 4)
    sequence.load_state_dict(window.state_dict())
    windows = LeRobotDataset("local/wm", root=recorded, delta_timestamps=_delta_timestamps(window.config, meta))
    segments = LeRobotDataset("local/wm", root=recorded, delta_timestamps=_delta_timestamps(sequence.config, meta))
    second_episode = int(meta.episodes["dataset_from_index"][1])
    # One segment at the second episode's second frame (two of its four windows start before
    # the episode), one at the first episode's last frame (padded after the end).
    picked = [second_episode + 1, second_episode - 1]
    collate = torch.utils.data.default_collate
    segment_batch = collate([segments[i] for i in picked])
    window_batch = collate([windows[s] for i in picked for s in range(i - 3, i + 1) if s >= (
        second_episode if i >= second_episode else 0)])
    assert len(window_batch["action"]) == 2 + 4
    torch.manual_seed(1)
    loss_w, _ = window.train()(window_batch)
    torch.manual_seed(1)
    loss_s, _ = sequence.train()(segment_batch)
    assert loss_s.item() == pytest.approx(loss_w.item(), rel=1e-5)


def test_lerobot_train_trains_the_sequence_pass(recorded, tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "train"
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=vtlwm", "--policy.device=cpu",
         "--policy.push_to_hub=false", f"--policy.history={H}", "--policy.image_size=32", "--policy.patch_size=16",
         "--policy.embed_dim=32", "--policy.encoder_heads=2", "--policy.encoder_depth=1", "--policy.predictor_depth=1",
         "--policy.predictor_dim=32", "--policy.predictor_heads=2", "--policy.sigreg_projections=32",
         "--policy.training_pass=sequence",
         f"--policy.segment_length={H + 5}", "--dataset.repo_id=local/wm", f"--dataset.root={recorded}",
         "--steps=2", "--batch_size=2", "--save_freq=2", "--num_workers=0", "--wandb.enable=false",
         f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, env=dict(os.environ, HF_HUB_OFFLINE="1"), check=False,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["training_pass"] == "sequence" and saved["segment_length"] == H + 5
    # The frozen API is the same whichever pass trained the model.
    policy = VTLWMPolicy.from_pretrained(checkpoint).eval()
    states = torch.randn(1, H, 32 + 14)
    assert policy.rollout(states, torch.zeros(1, H - 1, 14), torch.zeros(1, 4, 14)).shape == (1, 4, 32 + 14)


def test_dataset_without_torque_names_the_missing_feature(recorded, tmp_path):
    meta = LeRobotDataset("local/wm", root=recorded).meta
    features = {k: v for k, v in meta.features.items() if k != "observation.torque"}
    cfg = VTLWMConfig(device="cpu", push_to_hub=False)
    cfg.input_features = {k: v for k, v in dataset_to_policy_features(features).items() if k != "action"}
    cfg.output_features = {"action": dataset_to_policy_features(features)["action"]}
    with pytest.raises(ValueError, match="needs the dataset feature 'observation.torque'"):
        VTLWMPolicy(cfg)


def test_encoded_dataset_equals_encoding_each_frame_on_the_fly(recorded):
    dataset = LeRobotDataset("local/wm", root=recorded)
    policy = tiny_policy(dataset.meta).eval()
    tensors = encode_dataset(policy, dataset, batch_size=64)
    assert tensors["x"].shape == (dataset.num_frames, 32 + 14)
    assert tensors["index"].tolist() == list(range(dataset.num_frames))
    frame = dataset[5]
    with torch.no_grad():
        direct = policy.encode_observations({c: frame[c][None] for c in policy.cameras}, frame["observation.torque"][None])
    assert torch.allclose(direct[0], tensors["x"][5], atol=1e-5)


def test_untrained_model_scores_exactly_like_repeating_the_last_state(recorded):
    dataset = LeRobotDataset("local/wm", root=recorded)
    policy = tiny_policy(dataset.meta).eval()
    evaluation = evaluate(policy, dataset, dataset, stride=5, batch_size=32)
    results, (measured, predicted) = evaluation.results, evaluation.torque_trace
    assert evaluation.windows > 10
    assert set(results) == {"VTLWM", "repeat last state", "training-set mean", "linear one-step"}
    assert results["VTLWM"]["visual_cos"] == pytest.approx(results["repeat last state"]["visual_cos"], abs=1e-6)
    assert results["VTLWM"]["torque_mae"] == pytest.approx(results["repeat last state"]["torque_mae"], abs=1e-6)
    assert measured.shape == predicted.shape and measured.shape[1] == 14
    # The per-step errors average (and, squared, add up) to the errors over all H_f steps.
    for method, per_step in evaluation.horizon.items():
        assert len(per_step) == 4
        for key in ("visual_cos", "torque_mae", "torque_mse"):
            assert sum(m[key] for m in per_step) / 4 == pytest.approx(results[method][key], rel=1e-5)
        assert sum(m["torque_rmse"] ** 2 for m in per_step) / 4 == pytest.approx(results[method]["torque_mse"],
                                                                                 rel=1e-5)
    # Repeating the last state errs more the further ahead it is scored.
    repeat = evaluation.horizon["repeat last state"]
    assert repeat[0]["torque_mae"] < repeat[-1]["torque_mae"]
    linear = results["linear one-step"]
    assert evaluation.linear_ridge in RIDGE_GRID
    assert all(torch.isfinite(torch.tensor(list(linear.values())))) and linear != results["repeat last state"]


def test_linear_predictor_is_exact_on_a_linear_system():
    generator = torch.Generator().manual_seed(0)
    d_x, d_a, steps = 8, 3, 40
    scale = torch.tensor([1.0, 10.0, 0.01])  # actions of any scale
    a_matrix = torch.linalg.qr(torch.randn(d_x, d_x, generator=generator))[0] * 0.9  # stable: |eigenvalues| = 0.9
    b_matrix = torch.randn(d_x, d_a, generator=generator)
    x, actions, episodes = [], [], []
    for episode in range(3):
        state = torch.randn(d_x, generator=generator)
        for _ in range(steps):
            action = torch.randn(d_a, generator=generator) * scale
            x.append(state)
            actions.append(action)
            episodes.append(episode)
            state = a_matrix @ state + b_matrix @ action
    x, actions = torch.stack(x), torch.stack(actions)
    episode_index = torch.tensor(episodes)
    frame_index = torch.arange(len(x)) % steps
    w = fit_linear_predictor(x, actions, episode_index, frame_index, ridge=1e-9)
    assert (w[:, :d_x] - a_matrix).abs().max() < 1e-5
    assert ((w[:, d_x:-1] - b_matrix) * scale).abs().max() < 1e-5  # in units of x per typical action
    assert w[:, -1].abs().max() < 1e-5
    # Rolled out 10 steps under the recorded actions from every frame with 10 after it.
    rows = torch.tensor([r for r in range(len(x)) if frame_index[r] < steps - 10])
    future = actions[rows.unsqueeze(1) + torch.arange(10)]
    predicted = linear_rollout(w, x[rows], future)
    assert (predicted - x[rows.unsqueeze(1) + torch.arange(1, 11)]).abs().max() < 1e-4
    # Validated on held-back episodes, exact data asks for the least shrinkage.
    assert choose_ridge(x, actions, episode_index, frame_index) == RIDGE_GRID[0]
    # Only transitions within an episode enter the fit: read as one episode, the jumps
    # between episodes spoil it.
    one_episode = fit_linear_predictor(x, actions, torch.zeros_like(episode_index), torch.arange(len(x)), ridge=1e-9)
    assert (one_episode[:, :d_x] - a_matrix).abs().max() > 1e-2


def test_pixel_decoder_learns_the_training_frames_deterministically(recorded):
    dataset = LeRobotDataset("local/wm", root=recorded)
    policy = tiny_policy(dataset.meta).eval()
    latents = encode_dataset(policy, dataset, batch_size=64, keep_images=True)
    frames, z = latents["images"], latents["x"][:, :32]
    assert frames.shape == (dataset.num_frames, 3, 3, 32, 32) and frames.dtype == torch.uint8
    assert torch.equal(frames[5, 2], (dataset[5]["observation.images.top"] * 255).round().to(torch.uint8))
    decoder, losses = train_pixel_decoder(z, frames, steps=150, seed=0)
    mean_image_mse = pixel_mse(frames.float().mean(0) / 255, frames)
    assert losses[0] == pytest.approx(mean_image_mse, rel=0.2)  # it starts as the mean image
    assert pixel_mse(decode(decoder, z), frames) < 0.4 * mean_image_mse
    again = train_pixel_decoder(z, frames, steps=3, seed=0)[1]
    assert again == losses[:3] and train_pixel_decoder(z, frames, steps=3, seed=1)[1] != again


def test_lerobot_train_saves_the_checkpoint_before_an_offline_push_fails(recorded, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "train"
    result = subprocess.run(
        [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=vtlwm", "--policy.device=cpu",
         "--policy.push_to_hub=true", "--policy.repo_id=someone/vtlwm-test", "--policy.image_size=32",
         "--policy.patch_size=16", "--policy.encoder_depth=1", "--policy.predictor_depth=1",
         "--policy.predictor_dim=64", "--policy.predictor_heads=2", "--policy.sigreg_projections=32",
         "--dataset.repo_id=local/wm", f"--dataset.root={recorded}", "--steps=2", "--batch_size=2",
         "--save_freq=2", "--num_workers=0", "--wandb.enable=false", f"--output_dir={out}"],
        capture_output=True, text=True, timeout=600, env=dict(os.environ, HF_HUB_OFFLINE="1"),
    )
    assert result.returncode != 0
    assert "offline mode is enabled" in result.stderr
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    policy = VTLWMPolicy.from_pretrained(checkpoint)
    assert policy.config.history == 15 and (checkpoint / "policy_preprocessor.json").exists()


def test_eval_world_model_command(recorded, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    bin_dir = Path(sys.executable).parent
    dataset = LeRobotDataset("local/wm", root=recorded)
    checkpoint = tmp_path / "vtlwm"
    tiny_policy(dataset.meta).save_pretrained(checkpoint)
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    report = tmp_path / "eval"
    result = subprocess.run([str(bin_dir / "lerobot-imagine"), "eval-world-model", f"--world_model_path={checkpoint}",
                             f"--heldout=[{recorded}]", f"--train=[{recorded}]", f"--output_dir={report}",
                             "--decoder_steps=60", "--visual_windows=3"],
                            capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().splitlines()[-1].startswith("wrote world_model_eval.md/.csv")
    table = (report / "world_model_eval.md").read_text()
    for method in METHODS:
        assert f"| PressButton | {method} |" in table
    with open(report / "world_model_eval.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == list(METHODS)
    assert list(rows[0]) == ["task", "method", "windows", "visual_cos", "torque_mae", "torque_mse", "torque_rmse",
                             "torque_mae_normalized", "torque_rmse_normalized"]
    with open(report / "world_model_horizon.csv") as f:
        horizon = list(csv.DictReader(f))
    for method in METHODS:
        assert [int(r["k"]) for r in horizon if r["method"] == method and r["task"] == "PressButton"] == [1, 2, 3, 4]
    with open(report / "visual_predictions.csv") as f:
        (visual,) = list(csv.DictReader(f))
    assert visual["task"] == "PressButton" and int(visual["windows"]) == int(rows[0]["windows"])
    # The decoded true latent is the decoder's ceiling; the decoder, fit to these frames, beats their mean image.
    assert float(visual["decoded_truth"]) < float(visual["mean_image"])
    assert {"decoded_prediction", "repeat_frame", "decoder_train_mse", "decoder_seconds"} <= set(visual)
    assert "| PressButton |" in (report / "visual_predictions.md").read_text()
    for figure in ("torque", "world_model_horizon", "visual_predictions"):
        assert (report / f"{figure}_PressButton.png").stat().st_size > 10_000, figure
