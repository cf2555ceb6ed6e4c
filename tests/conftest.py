import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

# Module fixtures that tests of several folders use (a base holding the home pose, a small
# prepared replay buffer); defined in tests/support/.
from support.rl_fixtures import buffer, holding_base  # noqa: E402, F401
