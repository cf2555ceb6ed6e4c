"""What every PIPER task provides to the simulator.

A task adds its objects to the workcell spec, places them at reset (seeded through the
env's ``np_random``), updates any mechanism between control steps (a latch, say), and
judges the episode from physical state: success, and severe failures that end it as an
absorbing state.  Its scripted expert lives beside it in the same module.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import mujoco
import numpy as np

from ..operators import Operator

#: The table top spans x in [-0.35, 0.85] and y in [-0.4, 0.4] at z = 0 (see scene.xml).
TABLE_X = (-0.35, 0.85)
TABLE_Y = (-0.4, 0.4)
#: Arm bases (see scene.xml) and how far from them (m, horizontally) a tool can work.
ARM_BASES = np.array([[0.0, 0.22], [0.0, -0.22]])
ARM_REACH = 0.5


@dataclass(frozen=True)
class Placement:
    """Uniform randomization of an object's planar pose at reset."""

    x: tuple[float, float]
    y: tuple[float, float]
    yaw_deg: tuple[float, float]

    def sample(self, rng: np.random.Generator) -> tuple[float, float, float]:
        return (
            float(rng.uniform(*self.x)),
            float(rng.uniform(*self.y)),
            float(np.deg2rad(rng.uniform(*self.yaw_deg))),
        )


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def body_yaw(data: mujoco.MjData, body_id: int) -> float:
    """Heading of a body's x axis in the table plane."""
    xmat = data.xmat[body_id].reshape(3, 3)
    return float(np.arctan2(xmat[1, 0], xmat[0, 0]))


class FreeObject:
    """A free-floating rigid object of a task, found by name after compilation.

    ``max_travel`` (m): how far it may move from where it started before it counts as
    pushed out of place (a fixture the robot must not shove); ``None`` for parts the robot
    is meant to carry.
    """

    def __init__(self, name: str, max_travel: float | None = None):
        self.name = name
        self.max_travel = max_travel
        self.body = -1
        self.qpos_adr = -1
        self.dof_adr = -1

    def bind(self, model: mujoco.MjModel) -> None:
        body = model.body(self.name)
        joint = model.joint(body.jntadr[0])
        self.body, self.qpos_adr, self.dof_adr = body.id, int(joint.qposadr[0]), int(joint.dofadr[0])

    def place(self, data: mujoco.MjData, x: float, y: float, z: float, yaw: float) -> None:
        data.qpos[self.qpos_adr : self.qpos_adr + 3] = (x, y, z)
        data.qpos[self.qpos_adr + 3 : self.qpos_adr + 7] = yaw_quat(yaw)
        data.qvel[self.dof_adr : self.dof_adr + 6] = 0.0

    def position(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self.body].copy()


class Task(abc.ABC):
    """One contact-rich dual-arm task of the PIPER simulator."""

    #: Name used in gym ids (``piper/<name>-v0``) and in LeRobot's ``--env.task``.
    name: str
    #: Language instruction, passed to policies as the task string.
    description: str
    #: Episode length at 30 Hz before an ordinary time-out truncates it.
    max_episode_steps: int
    #: Any contact whose normal force exceeds this (N) counts as damage: severe failure.
    damage_force: float = 120.0

    @abc.abstractmethod
    def build(self, spec: mujoco.MjSpec) -> None:
        """Add the task's bodies, joints and equality constraints to the workcell spec."""

    def bind(self, model: mujoco.MjModel) -> None:
        """Look up the ids the task needs in the compiled model."""
        for obj in self.objects():
            obj.bind(model)

    @abc.abstractmethod
    def objects(self) -> list[FreeObject]:
        """Free objects watched for severe failure (off the table, out of reach, shoved)."""

    @abc.abstractmethod
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Randomize object poses and reset every mechanism (called before mj_forward)."""

    def after_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Advance task mechanisms once per control step (e.g. engage a latch)."""

    @abc.abstractmethod
    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        """Whether the task is accomplished, judged from physical state."""

    def progress(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, float]:
        """How far the task has got, as named numbers a person reads to see where an episode
        stopped (a button's travel in mm, whether it latched); empty when the task names none.
        The env reports them in every step's ``info["progress"]``; episode summaries keep each
        one's maximum over the episode."""
        return {}

    def severe_failure(self, model: mujoco.MjModel, data: mujoco.MjData, start: dict[str, np.ndarray]) -> str | None:
        """Name of the severe failure that happened, if any (objects lost)."""
        for obj in self.objects():
            pos = obj.position(data)
            if not (TABLE_X[0] < pos[0] < TABLE_X[1] and TABLE_Y[0] < pos[1] < TABLE_Y[1]) or pos[2] < -0.02:
                return f"{obj.name} fell off the table"
            if np.min(np.linalg.norm(ARM_BASES - pos[:2], axis=1)) > ARM_REACH:
                return f"{obj.name} is out of reach"
            if obj.max_travel is not None and np.linalg.norm(pos[:2] - start[obj.name][:2]) > obj.max_travel:
                return f"{obj.name} was pushed more than {obj.max_travel * 100:.0f} cm out of place"
        return None

    #: Keyword options this task's expert takes besides its noise (see :meth:`make_expert`).
    expert_options: tuple[str, ...] = ()

    def check_expert_options(self, options) -> None:
        """Refuse expert options this task does not have, naming the ones it has."""
        unknown = sorted(set(options) - set(self.expert_options))
        if unknown:
            raise ValueError(f"{self.name}'s expert has no option {', '.join(unknown)}; its options are "
                             f"{list(self.expert_options) or 'none'}.")

    @abc.abstractmethod
    def make_expert(self, env, expert_noise: float, rng: np.random.Generator, operator: Operator | None = None,
                    **options):
        """The scripted expert for this task (see ``envs.experts``) acting as ``operator``
        (see ``envs.operators``; None: the scripted expert itself), with its ``expert_options``."""
