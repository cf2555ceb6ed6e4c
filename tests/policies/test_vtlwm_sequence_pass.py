"""VTLWM's sequence pass: a batch of segments, each frame encoded once, trains exactly as
the window pass over the same windows (loss, gradients, BatchNorm statistics, one-step
predictions), and reads its segments from where LeRobot's delta indices put them."""

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_imagine.policies.vtlwm import VTLWMConfig, VTLWMPolicy

CAMS = ["observation.images.left_wrist", "observation.images.top"]
H, WINDOWS = 4, 5
SEGMENT = H + WINDOWS  # frames per segment: WINDOWS windows of H + 1 frames
TORQUE = "observation.torque"


def config(**overrides) -> VTLWMConfig:
    features = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 16, 16)) for cam in CAMS}
    features[TORQUE] = PolicyFeature(type=FeatureType.STATE, shape=(14,))
    kwargs = {"history": H, "horizon": 3, "image_size": 16, "patch_size": 8, "embed_dim": 16, "encoder_depth": 1,
              "encoder_heads": 2, "predictor_dim": 16, "predictor_depth": 2, "predictor_heads": 2,
              "action_embed_dim": 8, "sigreg_projections": 32, "segment_length": SEGMENT, "device": "cpu",
              "input_features": features,
              "output_features": {"action": PolicyFeature(type=FeatureType.ACTION, shape=(14,))}}
    return VTLWMConfig(**(kwargs | overrides))


def segments() -> dict:
    """Two segments in float64: the first begins two frames before its episode, the second
    ends three frames after its episode (LeRobot pads both with is_pad set)."""
    g = torch.Generator().manual_seed(0)
    data = {cam: torch.rand(2, SEGMENT, 3, 16, 16, generator=g, dtype=torch.float64) for cam in CAMS}
    data[TORQUE] = torch.randn(2, SEGMENT, 14, generator=g, dtype=torch.float64) * 2 + 1
    data["action"] = torch.randn(2, SEGMENT - 1, 14, generator=g, dtype=torch.float64)
    pad = torch.zeros(2, SEGMENT, dtype=torch.bool)
    pad[0, :2] = True
    pad[1, -3:] = True
    data[f"{TORQUE}_is_pad"] = pad
    data["action_is_pad"] = pad[:, :-1] | pad[:, 1:] & torch.tensor([False, True])[:, None]
    return data


def windows_of(data: dict) -> dict:
    """The window batch LeRobot gives for the same frames: one window per segment start s
    whose first frame is in its episode, in segment-then-start order."""
    cut = [(b, s) for b in range(2) for s in range(WINDOWS) if not data[f"{TORQUE}_is_pad"][b, s]]
    out = {}
    for key, value in data.items():
        length = H if key.startswith("action") else H + 1
        out[key] = torch.stack([value[b, s:s + length] for b, s in cut])
    return out


def pair() -> tuple[VTLWMPolicy, VTLWMPolicy]:
    torch.manual_seed(0)
    stats = {TORQUE: {"mean": torch.ones(14), "std": 2 * torch.ones(14)},
             "action": {"mean": torch.zeros(14), "std": torch.ones(14)}}
    window = VTLWMPolicy(config(), dataset_stats=stats)
    for block in window.predictor.blocks:  # actions and the predictor's output matter in these checks
        torch.nn.init.normal_(block.modulation.weight, std=0.1)
    torch.nn.init.normal_(window.predictor.out.weight, std=0.1)
    sequence = VTLWMPolicy(config(training_pass="sequence"), dataset_stats=stats)
    sequence.load_state_dict(window.state_dict())
    return window.double().train(), sequence.double().train()


def test_the_sequence_pass_trains_exactly_as_the_window_pass_on_the_same_windows():
    window, sequence = pair()
    data = segments()
    loss_w, logs_w = window(windows_of(data))
    loss_s, logs_s = sequence(data)
    assert len(windows_of(data)["action"]) == 2 * WINDOWS - 2  # the two windows before the episode are left out
    assert loss_s.item() == pytest.approx(loss_w.item(), rel=1e-12)
    for key in logs_w:
        assert logs_s[key] == pytest.approx(logs_w[key], rel=1e-10, abs=1e-14)
    loss_w.backward()
    loss_s.backward()
    for (name, p_w), p_s in zip(window.named_parameters(), sequence.parameters(), strict=True):
        assert p_w.grad is not None and p_w.grad.abs().sum() > 0, name
        torch.testing.assert_close(p_s.grad, p_w.grad, rtol=1e-9, atol=1e-12, msg=name)
    # The BatchNorm's running statistics move as they do over the window batch.
    torch.testing.assert_close(sequence.fuse[1].running_var, window.fuse[1].running_var, rtol=1e-12, atol=0)
    torch.testing.assert_close(sequence.fuse[1].running_mean, window.fuse[1].running_mean, rtol=1e-12, atol=1e-15)


def test_the_sequence_pass_makes_the_window_pass_one_step_predictions():
    window, sequence = pair()
    window.eval(), sequence.eval()
    data = segments()
    cut = windows_of(data)
    with torch.no_grad():
        seq = sequence.training_windows(data)
        predicted = sequence.predictor.predict(seq.states[:, :H], seq.modulations)
        # The frozen API the rollout and the critic use, one window at a time.
        states = window.encode_observations({cam: cut[cam] for cam in CAMS}, cut[TORQUE])
        expected = window.predict(states[:, :H], cut["action"])
    assert predicted.shape == (2 * WINDOWS - 2, H, 16 + 14)
    torch.testing.assert_close(seq.states, states, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(predicted, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(seq.frame_valid, ~cut[f"{TORQUE}_is_pad"])


def test_delta_indices_of_each_pass():
    assert config().observation_delta_indices == list(range(H + 1))
    assert config().action_delta_indices == list(range(H))
    seq = config(training_pass="sequence")
    assert seq.observation_delta_indices == list(range(-(WINDOWS - 1), H + 1))  # the sampled frame starts the last window
    assert seq.action_delta_indices == list(range(-(WINDOWS - 1), H))
    assert config(training_pass="sequence", segment_length=H + 1).observation_delta_indices == list(range(H + 1))


def test_bad_settings_and_batches_are_refused_by_name():
    with pytest.raises(ValueError, match="training_pass must be one of"):
        config(training_pass="segments")
    with pytest.raises(ValueError, match="segment_length 4 must be at least history \\+ 1 = 5"):
        config(training_pass="sequence", segment_length=H)
    _, sequence = pair()
    data = segments()
    with pytest.raises(ValueError, match=f"sequence pass trains on {SEGMENT} frames"):
        sequence({k: v[:, :H + 1] for k, v in data.items()})
    data[f"{TORQUE}_is_pad"][:] = True
    with pytest.raises(ValueError, match="No window of this segment batch starts inside an episode"):
        sequence(data)
