"""Builds the dual-arm PIPER workcell as a ``mujoco.MjSpec``.

The workcell (``assets/scene.xml``) holds the table, lights and the top camera; the
arm (``assets/piper_arm.xml``) is attached twice, at ``left_mount`` and ``right_mount``,
with the prefixes ``left_`` and ``right_``.  A task then adds its objects to the spec
before it is compiled, so every task shares the same arms, cameras and physics options.
"""

from __future__ import annotations

from pathlib import Path

import mujoco

ASSETS = Path(__file__).parent / "assets"
ARM_SIDES = ("left", "right")

#: Physics substeps per 30 Hz control step (timestep 1/600 s, set in scene.xml).
SUBSTEPS = 20
CONTROL_HZ = 30


def build_workcell_spec() -> mujoco.MjSpec:
    """The workcell with both arms attached; tasks add objects to ``spec.worldbody``."""
    spec = mujoco.MjSpec.from_file(str(ASSETS / "scene.xml"))
    for side in ARM_SIDES:
        arm = mujoco.MjSpec.from_file(str(ASSETS / "piper_arm.xml"))
        mount = spec.frame(f"{side}_mount")
        mount.attach_body(arm.body("base_link"), f"{side}_", "")
    return spec
