"""The simulated robot ``piper_sim`` under a client that sends several actions per
observation (LeRobot's async robot client executes a queue of actions between observations)."""

import logging

import numpy as np

from lerobot_imagine.envs import JOINT_NAMES
from lerobot_imagine.robots import PiperSim, PiperSimConfig


def test_actions_after_the_episode_end_are_not_applied_and_the_next_observation_starts_a_new_episode(caplog):
    sim = PiperSim(PiperSimConfig(task="PressButton", camera_names=[], seed=7))
    sim.connect()
    try:
        sim.env.task.max_episode_steps = 5  # a short time-out
        observation = sim.get_observation()
        hold = {f"{joint}.pos": observation[f"{joint}.pos"] for joint in JOINT_NAMES}
        with caplog.at_level(logging.INFO, logger="lerobot_imagine.robots.piper_sim"):
            for _ in range(5):
                sim.send_action(hold)
            assert sim.episode_done and not sim.outcome["is_success"]
            state = sim.env.data.qpos.copy()
            moved = {f"{joint}.pos": observation[f"{joint}.pos"] + 0.2 for joint in JOINT_NAMES}
            for _ in range(3):  # the rest of the client's queue
                sim.send_action(moved)
        np.testing.assert_array_equal(sim.env.data.qpos, state)
        ended = [r.getMessage() for r in caplog.records if "ended" in r.getMessage()]
        assert ended == ["piper_sim episode 0 (seed 7) ended after 5 steps: time-out"]
        sim.get_observation()
        assert (sim.episode_index, sim.episode_seed, sim.episode_done) == (1, 8, False)
    finally:
        sim.disconnect()
