"""VTLWM on real recorded datasets: training batches, frozen latents, evaluation."""

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features
from lerobot.policies.factory import make_policy

from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.policies.vtlwm.latents import encode_dataset
from lerobot_imagine.recording.record import PiperDatasetConfig, PiperRecordConfig, record
from lerobot_imagine.robots import PiperSimConfig
from lerobot_imagine.world_model_eval import evaluate

H = 6


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("wm") / "press"
    record(PiperRecordConfig(
        robot=PiperSimConfig(task="PressButton", image_height=32, image_width=32),
        dataset=PiperDatasetConfig(repo_id="local/wm", root=str(root), num_episodes=2, video=False),
    ))
    return root


def tiny_policy(meta) -> VTLWMPolicy:
    cfg = VTLWMConfig(history=H, horizon=4, image_size=32, patch_size=8, embed_dim=32, encoder_depth=1,
                      encoder_heads=2, predictor_dim=32, predictor_depth=1, predictor_heads=2, action_embed_dim=16,
                      sigreg_projections=64, device="cpu", push_to_hub=False)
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
    results, n_windows, (measured, predicted) = evaluate(policy, dataset, dataset, stride=5, batch_size=32)
    assert n_windows > 10
    assert set(results) == {"VTLWM", "repeat last state", "training-set mean"}
    assert results["VTLWM"]["visual_cos"] == pytest.approx(results["repeat last state"]["visual_cos"], abs=1e-6)
    assert results["VTLWM"]["torque_mae"] == pytest.approx(results["repeat last state"]["torque_mae"], abs=1e-6)
    assert measured.shape == predicted.shape and measured.shape[1] == 14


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
                             f"--heldout=[{recorded}]", f"--train=[{recorded}]", f"--output_dir={report}"],
                            capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    table = (report / "world_model_eval.md").read_text()
    for method in ("VTLWM", "repeat last state", "training-set mean"):
        assert f"| PressButton | {method} |" in table
    assert (report / "world_model_eval.csv").exists() and (report / "torque_PressButton.png").stat().st_size > 10_000
