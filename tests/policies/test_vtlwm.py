"""VTLWM: shapes, causality, rollout, SIGReg (also across processes), training, save/load."""

import os
import socket

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy
from lerobot_imagine.policies.vtlwm.sigreg import SIGReg

CAMS = ["observation.images.left_wrist", "observation.images.top"]
H = 6


def tiny_config(**overrides) -> VTLWMConfig:
    features = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 32, 32)) for cam in CAMS}
    features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
    features["observation.torque"] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
    kwargs = dict(
        history=H, horizon=4, image_size=32, patch_size=8, embed_dim=32, encoder_depth=1, encoder_heads=2,
        predictor_dim=32, predictor_depth=2, predictor_heads=2, action_embed_dim=16, sigreg_projections=64,
        device="cpu", input_features=features,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))},
    )
    kwargs.update(overrides)
    return VTLWMConfig(**kwargs)


def window(batch=3, frames=H + 1, seed=0):
    g = torch.Generator().manual_seed(seed)
    data = {cam: torch.rand(batch, frames, 3, 32, 32, generator=g) for cam in CAMS}
    data["observation.torque"] = torch.randn(batch, frames, 14, generator=g) * 2 + 1
    data["action"] = torch.randn(batch, frames - 1, 14, generator=g)
    return data


@pytest.fixture
def model():
    torch.manual_seed(0)
    policy = VTLWMPolicy(tiny_config(), dataset_stats={
        "observation.torque": {"mean": torch.ones(14), "std": 2 * torch.ones(14)},
        "action": {"mean": torch.zeros(14), "std": torch.ones(14)},
    })
    # Non-zero AdaLN and output layers so actions matter in these checks (training
    # starts them at zero: an untrained predictor repeats the last state).
    for block in policy.predictor.blocks:
        torch.nn.init.normal_(block.modulation.weight, std=0.1)
    torch.nn.init.normal_(policy.predictor.out.weight, std=0.1)
    return policy.eval()


def test_shapes_and_loss(model):
    model.train()
    loss, logs = model(window())
    assert loss.dim() == 0 and torch.isfinite(loss)
    assert set(logs) == {"loss_z", "loss_torque", "loss_sigreg"}
    model.eval()
    x = model.encode_observations({c: window()[c] for c in CAMS}, window()["observation.torque"])
    assert x.shape == (3, H + 1, 32 + 14)
    assert torch.allclose(x[..., 32:], (window()["observation.torque"] - 1) / 2)  # τ̂ from dataset stats


def test_untrained_predictor_repeats_the_last_state():
    policy = VTLWMPolicy(tiny_config()).eval()
    data = window()
    with torch.no_grad():
        x = policy.encode_observations({c: data[c] for c in CAMS}, data["observation.torque"])
        assert torch.allclose(policy.predict(x[:, :H], data["action"]), x[:, :H])


def test_predictor_is_causal(model):
    data = window()
    with torch.no_grad():
        x = model.encode_observations({c: data[c] for c in CAMS}, data["observation.torque"])[:, :H]
        base = model.predict(x, data["action"])
        later_state, later_action = x.clone(), data["action"].clone()
        later_state[:, 4] += 1.0
        later_action[:, 4] += 1.0
        changed = model.predict(later_state, later_action)
    assert torch.allclose(base[:, :4], changed[:, :4], atol=1e-6)
    assert not torch.allclose(base[:, 4:], changed[:, 4:], atol=1e-4)


def test_rollout_equals_repeated_one_step_predictions(model):
    data = window(frames=H + 1)
    future = torch.randn(3, 4, 14)
    with torch.no_grad():
        states = model.encode_observations({c: data[c] for c in CAMS}, data["observation.torque"])[:, :H]
        past = data["action"][:, : H - 1]
        rolled = model.rollout(states, past, future)
        window_x, actions, manual = states, torch.cat([past, future[:, :1]], 1), []
        for k in range(4):
            nxt = model.predict(window_x, actions)[:, -1:]
            manual.append(nxt)
            window_x = torch.cat([window_x[:, 1:], nxt], 1)
            actions = torch.cat([actions[:, 1:], future[:, k + 1 : k + 2]], 1) if k < 3 else actions
        assert torch.allclose(rolled, torch.cat(manual, 1), atol=1e-6)
        # K candidate chunks per window in one batched call
        candidates = torch.stack([future, future * 0, -future], dim=1)
        batched = model.rollout(states, past, candidates)
        assert batched.shape == (3, 3, 4, 46)
        assert torch.allclose(batched[:, 0], rolled, atol=1e-6)
        assert not torch.allclose(batched[:, 0], batched[:, 2], atol=1e-4)


def test_sigreg_is_small_for_gaussians_and_large_for_collapsed_or_shifted():
    reg = SIGReg(num_projections=256).eval()
    g = torch.Generator().manual_seed(0)
    gaussian = torch.randn(4096, 32, generator=g)
    normal_value = reg(gaussian).item()
    assert normal_value < 1.0
    assert reg(torch.zeros(4096, 32) + 0.01 * torch.randn(4096, 32, generator=g)).item() > 100 * normal_value
    assert reg(gaussian + 3.0).item() > 100 * normal_value
    assert reg(gaussian * 0.2).item() > 50 * normal_value


def test_sigreg_of_an_all_padded_batch_is_zero_and_differentiable():
    z = torch.randn(8, 4, requires_grad=True)
    value = SIGReg(num_projections=16)(z, mask=torch.zeros(8, dtype=torch.bool))
    value.backward()
    assert value.item() == 0.0 and torch.all(z.grad == 0)


def test_sigreg_gradient_pushes_collapsed_embeddings_apart():
    reg = SIGReg(num_projections=256).eval()
    z = (0.05 * torch.randn(1024, 16)).requires_grad_()
    spread = z.std().item()
    for _ in range(20):
        loss = reg(z)
        (grad,) = torch.autograd.grad(loss, z)
        z = (z - 0.05 * grad / grad.norm() * z.shape[0] ** 0.5).detach().requires_grad_()
    assert z.std().item() > 2 * spread


def _sigreg_worker(rank, world, port, z_all, mask_all, out):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    reg = SIGReg(num_projections=128).eval()
    z = z_all.chunk(world)[rank].clone().requires_grad_()
    value = reg(z, mask=mask_all.chunk(world)[rank])
    value.backward()
    out[rank] = (value.item(), z.grad)
    dist.destroy_process_group()


def test_sigreg_across_two_processes_equals_one_process_with_the_whole_batch():
    z_all = torch.randn(512, 24) * 0.7 + 0.2
    # Padded rows, unevenly spread: 40 on the first process, 5 on the second.
    mask_all = torch.ones(512, dtype=torch.bool)
    mask_all[:40] = False
    mask_all[300:305] = False
    reg = SIGReg(num_projections=128).eval()
    z = z_all.clone().requires_grad_()
    single = reg(z[mask_all])
    single.backward()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    manager = mp.Manager()
    out = manager.dict()
    mp.spawn(_sigreg_worker, args=(2, port, z_all, mask_all, out), nprocs=2, join=True)
    for rank in range(2):
        value, grad = out[rank]
        assert value == pytest.approx(single.item(), rel=1e-5)
        # Each process's shard gets the gradient of the global statistic (summed over the
        # two processes' identical losses, which data-parallel averaging halves again).
        assert torch.allclose(grad / 2, z.grad.chunk(2)[rank], atol=1e-6)
    # Without gathering, each shard would regularize its own statistic: different values.
    assert abs(reg(z_all[256:]).item() - single.item()) > 1e-3
    assert torch.all(z.grad[~mask_all] == 0)


def test_loss_falls_when_training(model):
    model.train()
    data = window(batch=8, seed=1)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(40):
        loss, _ = model(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        first = first if first is not None else loss.item()
    assert loss.item() < 0.5 * first


def test_save_load_round_trip_gives_identical_outputs(model, tmp_path):
    model.save_pretrained(tmp_path)
    loaded = VTLWMPolicy.from_pretrained(tmp_path).eval()
    data = window()
    with torch.no_grad():
        a = model.encode_observations({c: data[c] for c in CAMS}, data["observation.torque"])
        b = loaded.encode_observations({c: data[c] for c in CAMS}, data["observation.torque"])
        assert torch.equal(a, b)
        future = torch.randn(3, 4, 14)
        assert torch.equal(model.rollout(a[:, :H], data["action"][:, : H - 1], future),
                           loaded.rollout(b[:, :H], data["action"][:, : H - 1], future))


def test_missing_torque_or_camera_is_named():
    cfg = tiny_config()
    cfg.input_features.pop("observation.torque")
    with pytest.raises(ValueError, match="observation.torque"):
        VTLWMPolicy(cfg)
    with pytest.raises(ValueError, match="observation.images.right_wrist"):
        VTLWMPolicy(tiny_config(camera_keys=["observation.images.right_wrist"]))


def test_world_model_is_not_an_action_policy(model):
    with pytest.raises(NotImplementedError, match="world model"):
        model.select_action(window())
