"""PressButton: each arm presses and latches its own button on a loose console.

Stages: the left arm presses the left button until it latches and lifts off; the right
arm then does the same with the right button (the expert starts it as the left arm heads
home).  An operator who swaps the order (``envs.operators``) presses the right one first;
success does not depend on the order.  The console is a free 1.5 kg box placed at a random
pose, so a careless push can shove it out of reach (severe failure).

Each button is a sprung slide joint (600 N/m).  Pressed past the latch depth (6 mm) the
latch engages: the spring's rest position jumps to the bottom of the travel, the cap
drops away from the finger and stays down, and its colour turns from red to green.  In
the effort signal the press shows as a force that rises with depth and vanishes when the
button latches, as in the paper's press-button analysis.

The expert commands its fingertips ``PRESS_DEPTH`` (10.5 mm) into each button; the servo's
compliance leaves the real depth just past the latch.  ``press_depth_mm=(lo, hi)`` has
each press go its own depth, drawn uniformly from that range: demonstrations of varied
quality, as an operator who sometimes presses too lightly records them (a press commanded
less than about 10 mm deep often stops short of the latch).

Success: both buttons latched.  Severe failure: console off the table or moved more than
12 cm, or any contact above 120 N.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ..experts import GRIPPER_CLOSED, TIP_BELOW_TCP, ArmTarget, ScriptedExpert, Segment, nearest_equivalent_yaw
from ..operators import Operator
from .base import FreeObject, Placement, Task, body_yaw

CONSOLE_HALF = (0.06, 0.15, 0.02)
BUTTON_OFFSET_Y = 0.085
BUTTON_RADIUS = 0.014
BUTTON_PROTRUSION = 0.012
BUTTON_TRAVEL = 0.012
LATCH_DEPTH = 0.006
#: How far the expert commands its fingertips into a button (m).
PRESS_DEPTH = 0.0105
#: How high (m) above a cap's top the fingertips stop before pressing.
APPROACH_CLEARANCE = 0.04
#: Control steps a press holds at the bottom before lifting.
PRESS_DWELL = 8
LATCHED_REST = 0.0115
SPRING_STIFFNESS = 600.0
UNLATCHED_RGBA = (0.85, 0.15, 0.12, 1.0)
LATCHED_RGBA = (0.15, 0.8, 0.2, 1.0)
BUTTONS = ("left", "right")


class PressButton(Task):
    name = "PressButton"
    description = "Press the left button with the left arm, then the right button with the right arm."
    max_episode_steps = 300
    expert_options = ("press_depth_mm",)
    placement = Placement(x=(0.27, 0.33), y=(-0.03, 0.03), yaw_deg=(-15.0, 15.0))

    def __init__(self):
        self.console = FreeObject("console", max_travel=0.12)
        self.latched = {side: False for side in BUTTONS}

    def objects(self) -> list[FreeObject]:
        return [self.console]

    def build(self, spec: mujoco.MjSpec) -> None:
        console = spec.worldbody.add_body(name="console", pos=[0.3, 0, 0])
        console.add_freejoint(name="console_free")
        console.add_geom(
            name="console_base", type=mujoco.mjtGeom.mjGEOM_BOX, size=CONSOLE_HALF,
            pos=[0, 0, CONSOLE_HALF[2]], mass=1.5, rgba=[0.2, 0.22, 0.26, 1], friction=[0.8, 0.02, 0.001],
        )
        top = 2 * CONSOLE_HALF[2]
        for side, sign in zip(BUTTONS, (1.0, -1.0), strict=True):
            console.add_geom(
                name=f"{side}_button_bezel", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[BUTTON_RADIUS + 0.006, 0.001, 0], pos=[0, sign * BUTTON_OFFSET_Y, top + 0.001],
                rgba=[0.9, 0.9, 0.9, 1], contype=0, conaffinity=0, mass=0,
            )
            button = console.add_body(name=f"{side}_button", pos=[0, sign * BUTTON_OFFSET_Y, top])
            button.add_joint(
                name=f"{side}_button_press", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, -1],
                range=[0, BUTTON_TRAVEL], stiffness=SPRING_STIFFNESS, springref=0.0, damping=2.0,
                armature=0.001,
            )
            half_height = (BUTTON_PROTRUSION + BUTTON_TRAVEL) / 2
            button.add_geom(
                name=f"{side}_button_cap", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                size=[BUTTON_RADIUS, half_height, 0], pos=[0, 0, BUTTON_PROTRUSION - half_height],
                mass=0.02, rgba=list(UNLATCHED_RGBA), friction=[0.8, 0.02, 0.001],
            )
            spec.add_exclude(bodyname1="console", bodyname2=f"{side}_button")

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self.button_qpos = {s: int(model.joint(f"{s}_button_press").qposadr[0]) for s in BUTTONS}
        self.button_cap = {s: model.geom(f"{s}_button_cap").id for s in BUTTONS}
        self.button_body = {s: model.body(f"{s}_button").id for s in BUTTONS}

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y, yaw = self.placement.sample(rng)
        self.console.place(data, x, y, 0.0, yaw)
        for side in BUTTONS:
            self.latched[side] = False
            model.qpos_spring[self.button_qpos[side]] = 0.0
            model.geom_rgba[self.button_cap[side]] = UNLATCHED_RGBA

    def button_depth(self, data: mujoco.MjData, side: str) -> float:
        return float(data.qpos[self.button_qpos[side]])

    def after_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        for side in BUTTONS:
            if not self.latched[side] and self.button_depth(data, side) >= LATCH_DEPTH:
                self.latched[side] = True
                model.qpos_spring[self.button_qpos[side]] = LATCHED_REST
                model.geom_rgba[self.button_cap[side]] = LATCHED_RGBA

    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return all(self.latched.values())

    def progress(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, float]:
        """Each button's travel (mm; it latches at 6) and whether it has latched (0 or 1)."""
        out = {}
        for side in BUTTONS:
            out[f"{side}_button_mm"] = 1000.0 * self.button_depth(data, side)
            out[f"{side}_latched"] = float(self.latched[side])
        return out

    def make_expert(self, env, expert_noise: float, rng: np.random.Generator, operator: Operator | None = None,
                    press_depth_mm: tuple[float, float] | None = None) -> ScriptedExpert:
        """``press_depth_mm``: each press's commanded depth drawn from this range, from the
        expert's generator, instead of ``PRESS_DEPTH`` changed by the operator's ``depth_mm``."""
        depths = None if press_depth_mm is None else check_press_depth_mm(press_depth_mm)
        return ScriptedExpert(env, lambda expert: self._plan(expert, depths), expert_noise, rng, operator)

    def _plan(self, expert: ScriptedExpert, depths: tuple[float, float] | None):
        """Approach above a button (the operator's height and side), press it (the
        operator's aim and depth), dwell, lift straight up; if it did not latch, the operator
        may press once more as the expert would.  Then the other arm, in the order the
        operator takes."""
        data, operator = expert.env.data, expert.operator
        first, second = BUTTONS[::-1] if operator.swaps_order() else BUTTONS
        approach, above, pressed, retry = {}, {}, {}, {}
        for side in BUTTONS:
            if depths is None:
                depth = PRESS_DEPTH + operator.depth()
            else:
                depth = expert.rng.uniform(*depths) if depths[0] < depths[1] else depths[0]
            # Closed fingers press alike at any yaw that lines them up with the console.
            yaw = nearest_equivalent_yaw(body_yaw(data, self.console.body), expert.home[side].yaw)
            cap_top = data.xpos[self.button_body[side]] + np.array([0, 0, BUTTON_PROTRUSION])
            clearance = APPROACH_CLEARANCE + operator.approach_height()
            above[side] = ArmTarget(cap_top + np.array([0, 0, TIP_BELOW_TCP + clearance]), yaw, GRIPPER_CLOSED)
            approach[side] = above[side].moved(*operator.approach_side())
            # Command the tips 10.5 mm into the button: the servo's compliance leaves the
            # real depth past the 6 mm latch, and short of the latched cap at 11.5 mm.
            pressed[side] = above[side].moved(*operator.aim_error()[:2], dz=-(clearance + depth))
            retry[side] = above[side].moved(dz=-(clearance + PRESS_DEPTH))

        def press(side: str):
            yield Segment(30, **{side: pressed[side]})
            yield Segment(PRESS_DWELL)
            yield Segment(20, **{side: above[side]})
            if not self.latched[side] and operator.corrects():
                yield Segment(30, **{side: retry[side]})
                yield Segment(PRESS_DWELL)
                yield Segment(20, **{side: above[side]})

        yield Segment(35, **{first: approach[first]})
        yield from press(first)
        # The second arm sets off as the first one heads home, so "both arms at home" only
        # ever means "nothing pressed yet" (a policy sees the phase in the arms' poses, not
        # only in a few green pixels).
        yield Segment(35, **{first: expert.home[first], second: approach[second]})
        yield from press(second)
        yield Segment(30, **{second: expert.home[second]})


def check_press_depth_mm(press_depth_mm: tuple[float, float]) -> tuple[float, float]:
    """The range a press's commanded depth is drawn from, in metres."""
    deepest = 1000 * (BUTTON_TRAVEL + BUTTON_PROTRUSION)
    if len(press_depth_mm) != 2 or not 0 <= press_depth_mm[0] <= press_depth_mm[1] <= deepest:
        raise ValueError(f"press_depth_mm is the range [lo, hi] of a press's commanded depth into its button, with "
                         f"0 <= lo <= hi <= {deepest:g} mm; got {list(press_depth_mm)}.")
    return (press_depth_mm[0] / 1000, press_depth_mm[1] / 1000)
