"""Scripted experts: Cartesian waypoints for both arms, turned into joint targets by IK.

A task's expert is a *plan*: a generator function of the running expert that yields :class:`Segment` objects.  Each
segment moves each arm's tool from where the previous segment left it to a goal (tool
position, yaw about the vertical, gripper opening) along a minimum-jerk profile; the
plan reads the simulation between segments, so it can measure how an object sits in
the gripper after a grasp.  :class:`ScriptedExpert` runs a plan and returns one
14-dim joint-target action per control step, the same action a human teleoperator or
a policy would send.

The ``expert_noise`` knob perturbs every goal with Gaussian errors (``expert_noise × 6 mm`` in
position, ``expert_noise × 4°`` in yaw), which is how the expert produces failures.  The
expert acts as an :class:`~lerobot_imagine.envs.operators.Operator`: the plan draws its
approach, aim and depth from it, and :class:`ScriptedExpert` runs the plan at the
operator's pace, with its hesitations (the ``scripted`` operator changes nothing).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from .ik import ArmIK, tool_down_rotation
from .operators import DEFAULT_OPERATOR, Operator
from .scene import ARM_SIDES

POSITION_NOISE = 0.006
YAW_NOISE = np.deg2rad(4.0)
#: Fingertips sit this far below the tool centre point when the tool points down.
TIP_BELOW_TCP = 0.015
GRIPPER_OPEN = 0.035
GRIPPER_CLOSED = 0.0


@dataclass(frozen=True)
class ArmTarget:
    """Where one arm's tool should be: position (m), yaw (rad), gripper opening (m)."""

    pos: np.ndarray
    yaw: float
    gripper: float

    def moved(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0, **changes) -> ArmTarget:
        return replace(self, pos=self.pos + np.array([dx, dy, dz]), **changes)


Goal = ArmTarget | Callable[[], ArmTarget] | None


@dataclass
class Segment:
    """One stage of a plan: ``steps`` control steps towards each arm's goal (None: hold)."""

    steps: int
    left: Goal = None
    right: Goal = None


def nearest_equivalent_yaw(yaw: float, reference: float, period: float = np.pi) -> float:
    """``yaw`` shifted by multiples of ``period`` to lie closest to ``reference``."""
    return float(reference + (yaw - reference + period / 2) % period - period / 2)


def min_jerk(s: float) -> float:
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


class ScriptedExpert:
    """Runs a task plan as ``operator`` (None: the scripted expert itself) and returns
    joint-target actions, one per call."""

    def __init__(
        self,
        env,
        plan: Callable[[ScriptedExpert], Iterator[Segment]],
        expert_noise: float,
        rng: np.random.Generator,
        operator: Operator | None = None,
    ):
        self.env = env
        self.expert_noise = float(expert_noise)
        self.rng = rng
        self.operator = operator or Operator.for_episode(DEFAULT_OPERATOR, None)
        self.ik = {side: ArmIK(env.model, side) for side in ARM_SIDES}
        self.q = {side: env.arm_joint_positions(side) for side in ARM_SIDES}
        self.commanded: dict[str, ArmTarget] = {}
        for side in ARM_SIDES:
            pos, rot = self.ik[side].tool_pose(self.q[side])
            yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
            self.commanded[side] = ArmTarget(pos, yaw, env.gripper_opening(side))
        #: Where each arm's tool was when the expert started (plans return there).
        self.home: dict[str, ArmTarget] = dict(self.commanded)
        self._segment: Segment | None = None
        self._start: dict[str, ArmTarget] = {}
        self._goal: dict[str, ArmTarget] = {}
        self._step = 0
        self.finished = False
        self.plan = self._paced(plan(self))

    def _paced(self, segments: Iterator[Segment]) -> Iterator[Segment]:
        """The plan's segments at the operator's pace: each lasts ``duration_scale`` times its
        steps (at least one), and a hesitation may come before it.  A segment is taken from
        the plan only when it is due, so the plan reads the simulation as it is then."""
        while True:
            pause = self.operator.hesitation()
            if pause:
                yield Segment(pause)
            segment = next(segments, None)
            if segment is None:
                return
            yield replace(segment, steps=max(1, round(segment.steps * self.operator.duration_scale)))

    def wrist_margin(self, side: str, waypoints: list[ArmTarget], substeps: int = 12) -> float:
        """Smallest distance (rad) of joint6 to its limits along a path through ``waypoints``.

        Follows the path from the arm's current command the way the expert will, with
        warm-started IK on straight-line steps.  Plans use it to choose between tool yaws
        that grasp alike but turn the wrist different ways later.
        """
        ik, q, start = self.ik[side], self.q[side].copy(), self.commanded[side]
        margin = np.inf
        for goal in waypoints:
            for s in np.linspace(0.0, 1.0, substeps + 1)[1:]:
                pos = start.pos + s * (goal.pos - start.pos)
                yaw = start.yaw + s * (goal.yaw - start.yaw)
                q = ik.solve(q, pos, tool_down_rotation(yaw), iterations=8)
                margin = min(margin, ik.upper[5] - q[5], q[5] - ik.lower[5])
            start = goal
        return float(margin)

    def _begin(self, segment: Segment) -> None:
        self._segment, self._step = segment, 0
        for side in ARM_SIDES:
            goal = getattr(segment, side)
            goal = goal() if callable(goal) else goal
            start = self.commanded[side]
            if goal is None:
                goal = start
            elif self.expert_noise > 0:
                goal = goal.moved(
                    *self.rng.normal(0.0, self.expert_noise * POSITION_NOISE, 3),
                    yaw=goal.yaw + self.rng.normal(0.0, self.expert_noise * YAW_NOISE),
                )
            self._start[side], self._goal[side] = start, goal

    def __call__(self) -> np.ndarray:
        if self._segment is None or self._step >= self._segment.steps:
            segment = next(self.plan, None)
            if segment is None:
                self.finished = True
                segment = Segment(1)
            self._begin(segment)
        self._step += 1
        s = min_jerk(self._step / self._segment.steps)
        action = []
        for side in ARM_SIDES:
            a, b = self._start[side], self._goal[side]
            target = ArmTarget(a.pos + s * (b.pos - a.pos), a.yaw + s * (b.yaw - a.yaw), a.gripper + s * (b.gripper - a.gripper))
            self.commanded[side] = target
            self.q[side] = self.ik[side].solve(self.q[side], target.pos, tool_down_rotation(target.yaw), iterations=8)
            action.extend([*self.q[side], target.gripper])
        return np.asarray(action, dtype=np.float32)
