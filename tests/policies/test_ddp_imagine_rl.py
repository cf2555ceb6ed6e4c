"""imagine_rl under DDP as ``accelerate launch --multi_gpu --num_processes=N lerobot-train``
runs it: 2 CPU processes on gloo, each an ``Accelerator`` configured as lerobot-train
configures it, stepping through lerobot-train's own ``update_policy`` (forward, backward,
optimizer step, ``update()``), against one process with the whole batch.

The step's only random draw is the actor's reparameterization noise (the batch carries the
candidate chunks, as the fast learner's batches do).  Each rank draws its rows of the one
process's draw: torch's CPU generator fills a normal tensor sequentially, so rank r skips
the rows of the ranks before it.  With the same starting weights and the same global batch,
the gradients DDP averages, the Adam steps of the three parameter groups, the temperature
and the Polyak-averaged target critic must then match the one process within float
tolerance, and the two replicas must be identical."""

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from test_imagine_rl_policy import base, make_policy, transition_batch, world_model  # noqa: F401

from lerobot_imagine.frozen_bases import load_frozen_base
from lerobot_imagine.policies.vtlwm import VTLWMPolicy

BIN = Path(sys.executable).parent
GLOBAL_BATCH, STEPS, SEED = 8, 2, 100


def global_batch(step: int, latent_shape: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """Two 4-row transition batches of the policy tests, with the candidates a step decodes."""
    halves = [transition_batch(GLOBAL_BATCH // 2, seed=10 * step + half) for half in range(2)]
    batch = {key: torch.cat([h[key] for h in halves]) for key in halves[0]}
    g = torch.Generator().manual_seed(step)
    batch["candidates.fresh_noise"] = torch.randn(GLOBAL_BATCH, *latent_shape, generator=g)
    batch["candidates.fresh_chunks"] = torch.randn(GLOBAL_BATCH, 30, 14, generator=g)
    batch["candidates.next_chunks"] = torch.randn(GLOBAL_BATCH, 30, 14, generator=g)
    return batch


def train_steps(rank: int, world_size: int, port: int, folder: str) -> None:
    """STEPS lerobot-train steps on this rank's rows; saves the weights, the first step's
    reduced gradients and the optimizer's learning rates."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(world_size), LOCAL_WORLD_SIZE=str(world_size), OMP_NUM_THREADS="1")
    torch.set_num_threads(1)
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs
    from lerobot.scripts.lerobot_train import update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

    accelerator = Accelerator(cpu=True, step_scheduler_with_optimizer=False,
                              kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    assert accelerator.num_processes == world_size
    policy = make_policy(load_frozen_base(f"{folder}/base"), VTLWMPolicy.from_pretrained(f"{folder}/world_model"))
    optimizer = policy.config.get_optimizer_preset().build(policy.get_optim_params())
    names = {id(p): n for n, p in policy.named_parameters()}
    gradients = {}

    def keep_first_gradients(opt, *_):
        if not gradients:
            gradients.update({names[id(p)]: None if p.grad is None else p.grad.clone()
                              for group in opt.param_groups for p in group["params"]})

    optimizer.register_step_pre_hook(keep_first_gradients)
    policy, optimizer = accelerator.prepare(policy, optimizer)
    metrics = MetricsTracker(GLOBAL_BATCH, 100, 1, {k: AverageMeter(k) for k in ("loss", "grad_norm", "lr", "update_s")},
                             accelerator=accelerator)
    unwrapped = accelerator.unwrap_model(policy)
    rows = slice(rank * GLOBAL_BATCH // world_size, (rank + 1) * GLOBAL_BATCH // world_size)
    for step in range(STEPS):
        batch = {k: v[rows] for k, v in global_batch(step, unwrapped.noise_param.latent_shape).items()}
        torch.manual_seed(SEED + step)
        torch.randn(rows.start, unwrapped.noise_param.latent_dim)  # the rows of the ranks before this one
        update_policy(metrics, policy, batch, optimizer, grad_clip_norm=0.0, accelerator=accelerator)
    torch.save({"state": {k: v.clone() for k, v in unwrapped.state_dict().items()}, "gradients": gradients,
                "lrs": [group["lr"] for group in optimizer.param_groups]}, f"{folder}/{world_size}_{rank}.pt")
    accelerator.end_training()


def run(world_size: int, folder) -> list[dict]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(train_steps, args=(world_size, port, str(folder)), nprocs=world_size, join=True)
    return [torch.load(folder / f"{world_size}_{rank}.pt", weights_only=True) for rank in range(world_size)]


@pytest.fixture(scope="module")
def folder(tmp_path_factory, base, world_model):  # noqa: F811
    folder = tmp_path_factory.mktemp("ddp")
    base.policy.save_pretrained(folder / "base")
    for processor in (base.preprocessor, base.postprocessor):
        processor.save_pretrained(folder / "base")
    world_model.save_pretrained(folder / "world_model")
    return folder


def test_two_gloo_processes_make_the_update_of_one_process_with_the_global_batch(folder, base, world_model):  # noqa: F811
    (one,) = run(1, folder)
    first, second = run(2, folder)
    start = make_policy(base, world_model).state_dict()

    for key, value in first["state"].items():
        assert torch.equal(value, second["state"][key]), f"the replicas differ in {key}"
    assert first["gradients"].keys() == one["gradients"].keys()
    for name, gradient in one["gradients"].items():
        if gradient is None:  # a parameter no loss reaches (key biases under softmax) stays without one
            assert first["gradients"][name] is None, name
        else:
            torch.testing.assert_close(first["gradients"][name], gradient, rtol=1e-4, atol=1e-6, msg=name)
    moved = []
    for key, value in one["state"].items():
        torch.testing.assert_close(first["state"][key], value, rtol=1e-4, atol=1e-6, msg=key)
        moved.append((key.split(".")[0], not torch.equal(value, start[key])))
    for part in ("actor", "action_critic", "noise_critic", "target_critic", "log_temperature"):
        assert any(m for p, m in moved if p == part), f"{part} did not move"
    config = make_policy(base, world_model).config
    assert first["lrs"] == one["lrs"] == [config.actor_lr, config.critic_encoder_lr, config.critic_lr]


def test_accelerate_launch_trains_imagine_rl_with_two_processes_on_the_buffer(buffer):
    out = buffer / "train_ddp"
    log_file = buffer / "train_ddp.log"
    # A port of its own (not accelerate's default 29500), and its own process group, so that a
    # hung rendezvous is killed whole and its log shows where it stopped.
    with log_file.open("w") as log_stream:
        process = subprocess.Popen(
            [str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
             "--main_process_port=0", "--mixed_precision=no", "--dynamo_backend=no", str(BIN / "lerobot-train"),
             "--policy.type=imagine_rl", "--policy.device=cpu", "--policy.push_to_hub=false",
             f"--policy.base_policy_path={buffer / 'base'}", f"--policy.world_model_path={buffer / 'wm'}",
             "--policy.world_model_embed_dim=32",
             f"--policy.world_model_inputs_path={buffer / 'buffer' / 'world_model_inputs.safetensors'}",
             "--policy.num_critics=2", "--dataset.repo_id=local/buffer_transitions",
             f"--dataset.root={buffer / 'buffer' / 'transitions'}", "--steps=2", "--batch_size=2", "--num_workers=0",
             "--log_freq=1", "--save_freq=2", "--wandb.enable=false", f"--output_dir={out}"],
            stdout=log_stream, stderr=subprocess.STDOUT, cwd=buffer, start_new_session=True,
            env=dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL="egl", OMP_NUM_THREADS="1"))
        try:
            returncode = process.wait(timeout=300)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            pytest.fail("accelerate launch did not finish in 300 s; its log ends:\n" + log_file.read_text()[-4000:])
    log = log_file.read_text()
    assert returncode == 0, log[-4000:]
    assert "Effective batch size: 2 x 2 = 4" in log and "action_critic_loss" in log
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
