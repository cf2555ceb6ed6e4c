"""Fixtures of the serving tests: the tiny checkpoints and a plain loopback server, started once
for all of them."""

import pytest
from serving_parts import Served, save_checkpoints


@pytest.fixture(scope="session")
def checkpoints(tmp_path_factory):
    return save_checkpoints(tmp_path_factory.mktemp("checkpoints"))


@pytest.fixture(scope="session")
def server(tmp_path_factory, checkpoints):
    """``lerobot-imagine serve`` on loopback with its default protections, serving the Imagine-RL
    checkpoint and the 7-joint flow_base."""
    served = Served(tmp_path_factory.mktemp("server"), checkpoints["imagine_rl"],
                    f"--policy_paths=[{checkpoints['seven_joints']}]")
    yield served
    served.close()
