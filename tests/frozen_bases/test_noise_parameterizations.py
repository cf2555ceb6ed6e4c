"""Noise parameterizations of the actor: shapes, unit variance, invertibility, bad input."""

import pytest
import torch

from lerobot_imagine.frozen_bases import (
    FullChunkNoise,
    KnotNoise,
    NoiseParameterizationConfig,
    RepeatedRowNoise,
    SteeredSubspaceNoise,
    make_noise_parameterization,
)

H_A, A = 30, 14


@pytest.mark.parametrize(
    "param, latent_shape",
    [(FullChunkNoise(H_A, A), (30, 14)), (KnotNoise(H_A, A, knots=4), (4, 14)), (RepeatedRowNoise(H_A, A), (14,))],
)
def test_latents_map_to_chunks_of_the_base_shape(param, latent_shape):
    assert param.latent_shape == latent_shape
    w = torch.randn(5, *latent_shape)
    assert param.to_chunk(w).shape == (5, H_A, A)


@pytest.mark.parametrize("param", [FullChunkNoise(H_A, A), KnotNoise(H_A, A, knots=5), RepeatedRowNoise(H_A, A),
                                   SteeredSubspaceNoise(H_A, A, modes=2)])
def test_standard_normal_latents_give_standard_normal_noise(param):
    chunk = param.to_chunk(torch.randn(20000, *param.latent_shape))
    assert torch.allclose(chunk.mean(0), torch.zeros(H_A, A), atol=0.05)
    assert torch.allclose(chunk.std(0), torch.ones(H_A, A), atol=0.05)


@pytest.mark.parametrize("param", [FullChunkNoise(H_A, A), KnotNoise(H_A, A, knots=6), RepeatedRowNoise(H_A, A),
                                   SteeredSubspaceNoise(H_A, A, modes=3)])
def test_from_chunk_inverts_to_chunk(param):
    w = torch.randn(3, *param.latent_shape, dtype=torch.float64)
    assert torch.allclose(param.from_chunk(param.to_chunk(w)), w, atol=1e-10)


def test_knots_are_hit_exactly_and_interpolated_smoothly():
    param = KnotNoise(31, 2, knots=4)  # knots fall on steps 0, 10, 20, 30
    w = torch.randn(1, 4, 2)
    chunk = param.to_chunk(w)
    for k, step in enumerate((0, 10, 20, 30)):
        assert torch.allclose(chunk[0, step], w[0, k])
    # Consecutive steps are strongly correlated, unlike independent full-chunk noise.
    many = param.to_chunk(torch.randn(20000, 4, 2))
    corr = torch.corrcoef(torch.stack([many[:, 4, 0], many[:, 5, 0]]))[0, 1]
    assert corr > 0.9


def test_gradient_flows_through_the_parameterization():
    param = KnotNoise(H_A, A)
    w = torch.randn(2, *param.latent_shape, requires_grad=True)
    param.to_chunk(w).sum().backward()
    assert w.grad is not None and torch.all(w.grad != 0)


@pytest.mark.parametrize(
    "bad, message",
    [
        (torch.randn(2, 30, 13), r"shape \(batch, 30, 14\), got \(2, 30, 13\)"),
        (torch.randn(30, 14), r"shape \(batch, 30, 14\)"),
        (torch.zeros(2, 30, 14, dtype=torch.int64), "floating-point tensor, got torch.int64"),
        ([[0.0] * 14] * 30, "floating-point tensor, got list"),
    ],
)
def test_noise_of_the_wrong_shape_or_dtype_is_a_clear_error(bad, message):
    with pytest.raises(ValueError, match=message):
        FullChunkNoise(H_A, A).to_chunk(bad)


def test_factory_names_and_errors():
    assert isinstance(make_noise_parameterization("knots", H_A, A, knots=3), KnotNoise)
    with pytest.raises(ValueError, match="Unknown noise parameterization 'spline'"):
        make_noise_parameterization("spline", H_A, A)
    with pytest.raises(ValueError, match="knots must be between 2 and the horizon"):
        KnotNoise(H_A, A, knots=1)


def test_steered_subspace_keeps_the_whole_chunk_standard_normal_and_steers_only_its_modes():
    param = SteeredSubspaceNoise(H_A, A, modes=1)
    assert param.latent_shape == (1, A)
    # Far from N(0, I) in the steered direction, the rest of the chunk stays i.i.d. N(0, 1).
    w = torch.full((20000, 1, A), 3.0)
    chunk = param.to_chunk(w)
    assert torch.allclose(chunk.mean(0), torch.full((H_A, A), 3.0 / H_A ** 0.5), atol=0.05)
    residual = chunk - chunk.mean(1, keepdim=True)
    assert torch.allclose(residual.var(0).sum(0), torch.full((A,), H_A - 1.0), rtol=0.05)
    # Each call draws the unsteered part afresh; the steered coefficients are exact.
    assert not torch.allclose(param.to_chunk(w[:2]), param.to_chunk(w[:2]))
    assert torch.allclose(param.from_chunk(param.to_chunk(w[:2])), w[:2], atol=1e-5)
    with pytest.raises(ValueError, match="steered modes must be between 1 and the horizon 30, got 31"):
        SteeredSubspaceNoise(H_A, A, modes=31)
    assert isinstance(make_noise_parameterization("steered_subspace", H_A, A, modes=2), SteeredSubspaceNoise)


def test_one_home_for_the_choice_the_policy_and_the_loop_default_to_it_and_build_the_same():
    from lerobot_imagine.policies.imagine_rl import ImagineRLConfig
    from lerobot_imagine.rl.online import OnlineTrainConfig

    default = NoiseParameterizationConfig()
    assert NoiseParameterizationConfig.of(ImagineRLConfig()) == default
    assert NoiseParameterizationConfig.of(OnlineTrainConfig()) == default
    choice = NoiseParameterizationConfig("steered_subspace", modes=2)
    policy = ImagineRLConfig(**choice.fields())
    assert policy.noise_parameterization_config == choice == NoiseParameterizationConfig.of(choice.fields())
    assert isinstance(choice.build(H_A, A), SteeredSubspaceNoise) and choice.build(H_A, A).latent_shape == (2, A)
    with pytest.raises(ValueError, match="Unknown noise parameterization 'spline'"):
        OnlineTrainConfig(noise_parameterization="spline")
    with pytest.raises(ValueError, match="Unknown noise parameterization 'spline'"):
        ImagineRLConfig(noise_parameterization="spline")


def test_a_mismatch_is_refused_naming_both_and_unused_sizes_do_not_count():
    knots = NoiseParameterizationConfig("knots", knots=4)
    knots.check_same(NoiseParameterizationConfig("knots", knots=4, modes=3), "a", "b")
    NoiseParameterizationConfig("full_chunk", knots=2).check_same(NoiseParameterizationConfig(), "a", "b")
    with pytest.raises(ValueError, match="Noise parameterizations differ: the checkpoint has knots with "
                                         "noise_knots=4, the flags knots with noise_knots=5"):
        knots.check_same(NoiseParameterizationConfig("knots", knots=5), "the checkpoint", "the flags")
    with pytest.raises(ValueError, match="a has steered_subspace with noise_modes=2, b full_chunk;"):
        NoiseParameterizationConfig("steered_subspace", modes=2).check_same(NoiseParameterizationConfig(), "a", "b")


def test_the_loop_refuses_to_continue_a_checkpoint_of_another_parameterization(tmp_path):
    import json
    from types import SimpleNamespace

    from lerobot_imagine.rl.online import OnlineTrainConfig, OnlineTraining

    saved = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved.mkdir(parents=True)
    (saved / "config.json").write_text(json.dumps({"type": "imagine_rl", "noise_parameterization": "steered_subspace",
                                                   "noise_knots": 4, "noise_modes": 2}))

    def check(**flags):
        loop = SimpleNamespace(train_dir=tmp_path / "train", cfg=OnlineTrainConfig(**flags))
        OnlineTraining.check_checkpoint_config(loop)

    check(noise_parameterization="steered_subspace", noise_modes=2)
    with pytest.raises(ValueError, match=r"the checkpoint .*pretrained_model has steered_subspace with "
                                         r"noise_modes=2, this loop's flags .* steered_subspace with noise_modes=1"):
        check(noise_parameterization="steered_subspace", noise_modes=1)
    with pytest.raises(ValueError, match=r"this loop's flags \(.*\) full_chunk;"):
        check()
