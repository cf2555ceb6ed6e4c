"""The four tasks: randomized placement, success and severe failure from physical state,
the scripted experts, and the contact events in the torque signal."""

import logging

import mujoco
import numpy as np
import pytest

from lerobot_imagine.envs import MUJOCO_LOGGER, TASKS, PiperEnv
from lerobot_imagine.envs.tasks.press_button import LATCH_DEPTH


def run_expert(env, seed, expert_noise=0.0, record=None, **options):
    obs, info = env.reset(seed=seed)
    expert = env.make_expert(expert_noise=expert_noise, seed=seed, **options)
    for _ in range(env.task.max_episode_steps):
        obs, reward, terminated, truncated, info = env.step(expert())
        if record is not None:
            record(obs)
        if terminated:
            break
    return info


@pytest.mark.parametrize("task", list(TASKS))
def test_reset_randomizes_object_pose_within_ranges(task):
    env = PiperEnv(task, cameras=())
    poses = []
    for seed in range(6):
        env.reset(seed=seed)
        poses.append(np.concatenate([env.data.xpos[obj.body] for obj in env.task.objects()]))
    poses = np.array(poses)
    assert np.all(poses.std(axis=0)[[0, 1]] > 1e-3)  # x and y vary with the seed
    env.reset(seed=3)
    again = np.concatenate([env.data.xpos[obj.body] for obj in env.task.objects()])
    np.testing.assert_array_equal(again, poses[3])
    for obj in env.task.objects():  # objects start resting on the table, not in it
        assert env.data.xpos[obj.body][2] >= -1e-6


@pytest.mark.parametrize("task, seeds", [("PressButton", [0, 1]), ("PegInHole", [0, 1])])
def test_clean_expert_succeeds(task, seeds):
    env = PiperEnv(task, cameras=())
    for seed in seeds:
        info = run_expert(env, seed)
        assert info["is_success"], (task, seed, info)
        assert not info["is_severe_failure"]


def test_press_button_expert_never_rests_both_arms_before_finishing():
    """Both arms at home means "nothing pressed yet": the right arm sets off before the
    left one is back, so a policy can read the phase from the arms' poses."""
    env = PiperEnv("PressButton", cameras=())
    env.reset(seed=0)
    home = {side: env.arm_joint_positions(side) for side in ("left", "right")}
    expert = env.make_expert(expert_noise=0.0, seed=0)
    both_home, left_latched_at = [], None
    for step in range(env.task.max_episode_steps):
        _, _, terminated, _, info = env.step(expert())
        at_home = [np.linalg.norm(env.arm_joint_positions(s) - home[s]) < 0.02 for s in home]
        both_home.append(all(at_home))
        if left_latched_at is None and env.task.latched["left"]:
            left_latched_at = step
        if terminated:
            break
    assert info["is_success"]
    assert left_latched_at is not None and not any(both_home[left_latched_at:])


def test_press_depth_decides_whether_the_expert_latches_the_buttons():
    """A press commanded 4 mm into its button stops short of the 6 mm latch; 14 mm latches.
    A range draws each press's depth, so one episode's two presses differ."""
    env = PiperEnv("PressButton", cameras=())
    deepest = {}

    def track(_obs):
        for side in ("left", "right"):
            deepest[side] = max(deepest.get(side, 0.0), env.task.progress(env.model, env.data)[f"{side}_button_mm"])

    info = run_expert(env, 0, record=track, press_depth_mm=(4.0, 4.0))
    assert not info["is_success"] and not info["is_severe_failure"]
    assert 1.0 < deepest["left"] < 1000 * LATCH_DEPTH and deepest["right"] < 1000 * LATCH_DEPTH, deepest
    assert run_expert(env, 0, press_depth_mm=(14.0, 14.0))["is_success"]
    latched = [run_expert(env, seed, press_depth_mm=(4.0, 14.0))["progress"]["left_latched"] for seed in range(8)]
    assert 0 < sum(latched) < 8, latched


def test_an_expert_option_the_task_lacks_is_refused():
    env = PiperEnv("PegInHole", cameras=())
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"PegInHole's expert has no option press_depth_mm; its options are none"):
        env.make_expert(seed=0, press_depth_mm=(7.0, 15.0))
    with pytest.raises(ValueError, match=r"press_depth_mm is the range \[lo, hi\] .* got \[9.0, 7.0\]"):
        PiperEnv("PressButton", cameras=()).task.make_expert(env, 0.0, np.random.default_rng(0), press_depth_mm=(9.0, 7.0))


def test_noisy_expert_fails_sometimes():
    env = PiperEnv("PegInHole", cameras=())
    outcomes = [run_expert(env, seed, expert_noise=2.5)["is_success"] for seed in range(6)]
    assert not all(outcomes)


def test_press_button_force_rises_with_depth_and_vanishes_when_latched():
    env = PiperEnv("PressButton", cameras=())
    cap = env.task.button_body["left"]
    trace = []  # (depth, contact force on the left cap, latched, left joint2 effort)

    def record(obs):
        force, total = np.zeros(6), 0.0
        for i in range(env.data.ncon):
            contact = env.data.contact[i]
            if cap in (env.model.geom_bodyid[contact.geom1], env.model.geom_bodyid[contact.geom2]):
                mujoco.mj_contactForce(env.model, env.data, i, force)
                total += force[0]
        trace.append((env.task.button_depth(env.data, "left"), total, env.task.latched["left"], obs["torque"][1]))

    run_expert(env, seed=0, record=record)
    trace = np.array(trace, dtype=float)
    depth, force, latched, shoulder = trace.T
    latch = int(np.argmax(latched))
    pressing = np.flatnonzero((force > 0.05) & (latched == 0))
    assert len(pressing) >= 4
    # Rising: force follows the spring, growing with depth up to the latch.
    assert np.corrcoef(depth[pressing], force[pressing])[0, 1] > 0.95
    assert force[latch] > 2.5 and depth[latch] >= LATCH_DEPTH
    # Vanishing: the cap drops away from the finger as soon as the latch engages.
    assert np.all(force[latch + 1 : latch + 10] < 0.05)
    # The joint effort carries the same event: it unloads while pressing, reloads after.
    onset = pressing[0]
    assert shoulder[latch] - shoulder[onset] > 0.8
    assert shoulder[latch] - shoulder[latch + 2] > 0.5


def test_console_pushed_off_the_table_is_a_severe_absorbing_failure():
    env = PiperEnv("PressButton", cameras=())
    obs, _ = env.reset(seed=0)
    env.task.console.place(env.data, 0.3, 0.6, 0.0, 0.0)  # beyond the table edge
    obs, reward, terminated, truncated, info = env.step(obs["agent_pos"])
    assert terminated and info["is_severe_failure"] and not info["is_success"]
    assert "console" in info["failure"]


def test_receptacle_shoved_out_of_place_is_a_severe_failure():
    env = PiperEnv("SocketPlugIn", cameras=())
    obs, _ = env.reset(seed=0)
    pos = env.task.receptacle.position(env.data)
    env.task.receptacle.place(env.data, pos[0] + 0.1, pos[1], 0.0, 0.0)
    _, _, terminated, _, info = env.step(obs["agent_pos"])
    assert terminated and info["is_severe_failure"] and "receptacle" in info["failure"]


def test_excessive_contact_force_is_damage():
    env = PiperEnv("PressButton", cameras=())
    obs, _ = env.reset(seed=0)
    env.task.damage_force = 5.0  # a fragile console: the expert's press breaks it
    expert = env.make_expert()
    for _ in range(200):
        obs, _, terminated, _, info = env.step(expert())
        if terminated:
            break
    assert info["is_severe_failure"] and "damage threshold" in info["failure"]


def test_unstable_simulation_is_a_severe_failure_with_a_finite_observation(tmp_path, monkeypatch, caplog):
    monkeypatch.chdir(tmp_path)
    env = PiperEnv("PegInHole", cameras=["top"], observation_height=32, observation_width=32)
    obs, _ = env.reset(seed=0)
    env.data.qvel[env.task.part.dof_adr] = 1e9
    with caplog.at_level(logging.WARNING, logger=MUJOCO_LOGGER.name):
        obs, _, terminated, _, info = env.step(obs["agent_pos"])
    assert terminated and info["failure"] == "simulation unstable"
    assert env.observation_space.contains(obs)
    # MuJoCo's warning went to the Python logger, not into a MUJOCO_LOG.TXT of the working folder.
    assert any("unstable" in record.getMessage() for record in caplog.records)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("task", ["PressButton", "PegInHole"])
def test_progress_says_how_far_an_episode_got(task):
    env = PiperEnv(task, cameras=())
    _, info = env.reset(seed=0)
    assert info["progress"] and set(info["progress"].values()) == {0.0}  # nothing done yet
    final = run_expert(env, 0)
    assert final["is_success"]
    if task == "PressButton":
        assert final["progress"]["left_latched"] == final["progress"]["right_latched"] == 1.0
        assert final["progress"]["right_button_mm"] >= 1000 * LATCH_DEPTH
    else:
        assert final["progress"]["insertion_mm"] >= 1000 * env.task.geometry.success_depth


def test_success_is_judged_from_state_for_insertion():
    env = PiperEnv("PegInHole", cameras=())
    env.reset(seed=0)
    assert not env.task.is_success(env.model, env.data)
    # Put the peg straight into the hole: seated to depth is success.
    port = env.data.site_xpos[env.task.port_site].copy()
    tip_below_body = env.data.xpos[env.task.part.body][2] - env.data.site_xpos[env.task.tip_site][2]
    env.task.part.place(env.data, port[0], port[1], port[2] - 0.018 + tip_below_body, 0.0)
    mujoco.mj_forward(env.model, env.data)
    assert env.task.is_success(env.model, env.data)


def test_peg_in_hole_expert_goes_home_when_the_peg_topples_before_the_grasp():
    """Seed 4: the peg, standing on its round nose, topples before the right gripper closes.
    The expert used to aim the unheld peg at the hole anyway and drove the right arm into
    the left one (126 N, a severe failure); it now notices the missed grasp and goes home."""
    env = PiperEnv("PegInHole", cameras=())
    env.reset(seed=4)
    expert = env.make_expert(expert_noise=0.0, seed=4)
    side = [env.model.body(env.model.geom_bodyid[g]).name.split("_")[0] for g in range(env.model.ngeom)]
    force, peak = np.zeros(6), 0.0
    for _ in range(env.task.max_episode_steps):
        _, _, terminated, _, info = env.step(expert())
        for i, contact in enumerate(env.data.contact[: env.data.ncon]):
            if {side[contact.geom1], side[contact.geom2]} == {"left", "right"}:
                mujoco.mj_contactForce(env.model, env.data, i, force)
                peak = max(peak, abs(force[0]))
        if terminated:
            break
    assert not info["is_severe_failure"], info
    assert peak < 1.0
    assert expert.finished
