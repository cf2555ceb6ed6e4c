"""The three insertion tasks share one mechanism: hold the receptacle, insert the part.

Stages (dual-arm): the left arm presses down on the receptacle's far side to hold it;
the right arm grasps the part from above, lifts it, aligns it with the port (the plan
measures how the part sits in the gripper after the grasp) and pushes it in along the
port axis.  Receptacle and part are free bodies placed at random poses.

A receptacle is a box with rectangular holes cut into one face, built from boxes (walls
around the holes plus a solid back), so the holes are real cavities with real
clearances.  A part is a grip body plus one or more tips that go into the holes.

Success: the part's tip reaches ``success_depth`` past the port entrance, inside the
hole.  Severe failure: receptacle or part off the table or pushed out of reach, or any
contact above the damage threshold (a jammed, forced insertion).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ..experts import (
    GRIPPER_CLOSED,
    GRIPPER_OPEN,
    TIP_BELOW_TCP,
    ArmTarget,
    ScriptedExpert,
    Segment,
    nearest_equivalent_yaw,
)
from ..ik import tool_down_rotation
from ..operators import Operator
from .base import FreeObject, Placement, Task, body_yaw

BOX = mujoco.mjtGeom.mjGEOM_BOX
#: A grasped part's grip body sits this close to the tool centre point (about 5 mm when held).
PART_HELD_DISTANCE = 0.02
#: How far (m) the tip may be from the port's axis and still count as inserted.
INSERTION_LATERAL_TOLERANCE = 0.01
#: The expert's open fingers stop this high (m) above the grasp before closing in.
GRASP_CLEARANCE = 0.05
#: The expert pushes the tip this fraction of the hole's depth past the port's entrance.
PUSH_DEPTH = 0.9
#: No offset from the port's axis.
ON_AXIS = np.zeros(3)


@dataclass(frozen=True)
class Hole:
    """A rectangular hole in the port face: centre (u, v) and half sizes (hu, hv)."""

    u: float
    v: float
    hu: float
    hv: float


@dataclass(frozen=True)
class InsertionGeometry:
    """Sizes (m) of one insertion task.

    The receptacle is a box of half sizes ``receptacle_half``.  Its port is on the top face
    (``vertical=True``, insertion along -z) or on the -y face (insertion along +y); the
    port face coordinates (u, v) are (x, y) on the top face and (x, z - port_height) on
    the side face.  The part's grip body has half sizes ``grip_half``; its tips (half
    sizes, offset along u) stick out of the grip's leading face by ``2 * tip_half[1]``
    along the insertion axis (its local +y, or -z when vertical).
    """

    receptacle_half: tuple[float, float, float]
    holes: tuple[Hole, ...]
    hole_depth: float
    vertical: bool
    grip_half: tuple[float, float, float]
    tip_half: tuple[float, float, float]
    tip_offsets_u: tuple[float, ...]
    success_depth: float
    receptacle_mass: float = 0.3
    part_mass: float = 0.04
    #: Side port only: height of the hole centres above the table.
    port_height: float = 0.0
    #: Round tip with a rounded nose instead of a box (the peg): a capsule of radius
    #: tip_half[0] and overall half-length tip_half[2].
    round_tip: bool = False
    #: Top port only: where on the top face (local x, y) the left arm presses to hold it.
    hold_point: tuple[float, float] = (0.0, 0.0)


def _cells(bounds: tuple[float, float], cuts: list[float]) -> list[tuple[float, float]]:
    edges = sorted({bounds[0], bounds[1], *[c for c in cuts if bounds[0] < c < bounds[1]]})
    return list(zip(edges[:-1], edges[1:], strict=False))


def _face_walls(u_bounds, v_bounds, holes: tuple[Hole, ...]) -> list[tuple[float, float, float, float]]:
    """Rectangles (u centre, v centre, half u, half v) tiling a face minus its holes."""
    u_cuts = [h.u + s * h.hu for h in holes for s in (-1, 1)]
    v_cuts = [h.v + s * h.hv for h in holes for s in (-1, 1)]
    walls = []
    for u0, u1 in _cells(u_bounds, u_cuts):
        for v0, v1 in _cells(v_bounds, v_cuts):
            uc, vc = (u0 + u1) / 2, (v0 + v1) / 2
            inside = any(abs(uc - h.u) < h.hu and abs(vc - h.v) < h.hv for h in holes)
            if not inside:
                walls.append((uc, vc, (u1 - u0) / 2, (v1 - v0) / 2))
    return walls


class InsertionTask(Task):
    """Base of SocketPlugIn, USBPlugIn and PegInHole; subclasses give sizes and placement."""

    geometry: InsertionGeometry
    receptacle_placement: Placement
    part_placement: Placement
    receptacle_rgba = (0.92, 0.92, 0.9, 1.0)
    part_rgba = (0.1, 0.1, 0.12, 1.0)
    tip_rgba = (0.85, 0.7, 0.3, 1.0)
    max_episode_steps = 400

    def __init__(self):
        self.receptacle = FreeObject("receptacle", max_travel=0.06)
        self.part = FreeObject("part")

    def objects(self) -> list[FreeObject]:
        return [self.receptacle, self.part]

    # -- building ---------------------------------------------------------------------------
    def build(self, spec: mujoco.MjSpec) -> None:
        g = self.geometry
        hx, hy, hz = g.receptacle_half
        rec = spec.worldbody.add_body(name="receptacle", pos=[0.3, 0.1, 0])
        rec.add_freejoint(name="receptacle_free")
        style = dict(rgba=list(self.receptacle_rgba), friction=[0.7, 0.02, 0.001])
        n_boxes = 0

        def add_box(center, half):
            nonlocal n_boxes
            rec.add_geom(name=f"receptacle_{n_boxes}", type=BOX, pos=list(center), size=list(half), **style)
            n_boxes += 1

        d = g.hole_depth
        if g.vertical:
            top = 2 * hz
            for u, v, su, sv in _face_walls((-hx, hx), (-hy, hy), g.holes):
                add_box((u, v, top - d / 2), (su, sv, d / 2))
            add_box((0, 0, (top - d) / 2), (hx, hy, (top - d) / 2))
        else:
            for u, v, su, sv in _face_walls((-hx, hx), (-g.port_height, 2 * hz - g.port_height), g.holes):
                add_box((u, -hy + d / 2, v + g.port_height), (su, d / 2, sv))
            add_box((0, d / 2, hz), (hx, hy - d / 2, hz))
        # Mass spread over the geoms by volume.
        total = sum(float(np.prod(geom.size)) for geom in rec.geoms)
        for geom in rec.geoms:
            geom.mass = g.receptacle_mass * float(np.prod(geom.size)) / total
        rec.add_site(name="port", pos=self._port_local(), size=[0.003, 0, 0], rgba=[0, 1, 0, 0], group=3)

        part = spec.worldbody.add_body(name="part", pos=[0.3, -0.1, 0.05])
        part.add_freejoint(name="part_free")
        part.add_geom(
            name="part_grip", type=BOX, size=list(g.grip_half), mass=g.part_mass * 0.8,
            rgba=list(self.part_rgba), friction=[1.0, 0.02, 0.001],
        )
        tx, ty, tz = g.tip_half
        for i, du in enumerate(g.tip_offsets_u):
            if g.round_tip:
                part.add_geom(
                    name=f"part_tip_{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[tx, tz - tx, 0],
                    pos=[du, 0, -g.grip_half[2] - tz], mass=g.part_mass * 0.2 / len(g.tip_offsets_u),
                    rgba=list(self.tip_rgba),
                )
            elif g.vertical:
                part.add_geom(
                    name=f"part_tip_{i}", type=BOX, size=[tx, ty, tz], pos=[du, 0, -g.grip_half[2] - tz],
                    mass=g.part_mass * 0.2 / len(g.tip_offsets_u), rgba=list(self.tip_rgba),
                )
            else:
                part.add_geom(
                    name=f"part_tip_{i}", type=BOX, size=[tx, ty, tz], pos=[du, g.grip_half[1] + ty, 0],
                    mass=g.part_mass * 0.2 / len(g.tip_offsets_u), rgba=list(self.tip_rgba),
                )
        part.add_site(name="part_tip", pos=self._tip_local(), size=[0.003, 0, 0], rgba=[1, 0, 0, 0], group=3)

    def _port_local(self) -> list[float]:
        g = self.geometry
        u = float(np.mean([h.u for h in g.holes]))
        v = float(np.mean([h.v for h in g.holes]))
        if g.vertical:
            return [u, v, 2 * g.receptacle_half[2]]
        return [u, -g.receptacle_half[1], g.port_height + v]

    def _tip_local(self) -> list[float]:
        g = self.geometry
        if g.vertical:
            return [0.0, 0.0, -g.grip_half[2] - 2 * g.tip_half[2]]
        return [0.0, g.grip_half[1] + 2 * g.tip_half[1], 0.0]

    def bind(self, model: mujoco.MjModel) -> None:
        super().bind(model)
        self.port_site = model.site("port").id
        self.tip_site = model.site("part_tip").id

    # -- episode ----------------------------------------------------------------------------
    def _part_rest_height(self) -> float:
        g = self.geometry
        if g.vertical:
            return 2 * g.tip_half[2] + g.grip_half[2]
        return g.grip_half[2]

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        x, y, yaw = self.receptacle_placement.sample(rng)
        self.receptacle.place(data, x, y, 0.0, yaw)
        x, y, yaw = self.part_placement.sample(rng)
        self.part.place(data, x, y, self._part_rest_height(), yaw)

    def insertion_axis(self, data: mujoco.MjData) -> np.ndarray:
        """World direction into the port."""
        if self.geometry.vertical:
            return np.array([0.0, 0.0, -1.0])
        return data.site_xmat[self.port_site].reshape(3, 3)[:, 1].copy()

    def part_axis(self, data: mujoco.MjData) -> np.ndarray:
        """World direction in which the part's tips point."""
        rot = data.site_xmat[self.tip_site].reshape(3, 3)
        return -rot[:, 2].copy() if self.geometry.vertical else rot[:, 1].copy()

    def insertion_depth(self, data: mujoco.MjData) -> tuple[float, float]:
        """(depth past the port entrance along its axis, lateral distance from its centre)."""
        offset = data.site_xpos[self.tip_site] - data.site_xpos[self.port_site]
        axis = self.insertion_axis(data)
        depth = float(offset @ axis)
        return depth, float(np.linalg.norm(offset - depth * axis))

    def is_success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        depth, lateral = self.insertion_depth(data)
        return depth >= self.geometry.success_depth and lateral < INSERTION_LATERAL_TOLERANCE

    def progress(self, model: mujoco.MjModel, data: mujoco.MjData) -> dict[str, float]:
        """How deep the tip is in the port (mm past its entrance, counted only within the
        success's lateral tolerance of its axis, else 0; success needs ``geometry.success_depth``)."""
        depth, lateral = self.insertion_depth(data)
        inside = lateral < INSERTION_LATERAL_TOLERANCE and depth > 0
        return {"insertion_mm": 1000.0 * depth if inside else 0.0}

    # -- expert -----------------------------------------------------------------------------
    def make_expert(self, env, expert_noise: float, rng: np.random.Generator,
                    operator: Operator | None = None) -> ScriptedExpert:
        return ScriptedExpert(env, self._plan, expert_noise, rng, operator)

    def _hold_target(self, data: mujoco.MjData) -> ArmTarget:
        """Where the left arm holds the receptacle, with closed fingers.

        Top port: fingertips pressed 6 mm into the top face at ``hold_point``.  Side port:
        fingers braced 4 mm into the back face (the one opposite the port), low, so the
        insertion push has something to push against.  Either way the left fingers open
        across the line to the port, so the two grippers meet with their narrow sides.
        """
        g = self.geometry
        rot = data.xmat[self.receptacle.body].reshape(3, 3)
        yaw = body_yaw(data, self.receptacle.body)
        hx, hy, hz = g.receptacle_half
        if g.vertical:
            local = np.array([*g.hold_point, 2 * hz + TIP_BELOW_TCP - 0.006])
            direction = rot @ (np.array([*g.hold_point, 0.0]) - np.array(self._port_local()))
            yaw = float(np.arctan2(direction[1], direction[0]))
        else:
            finger_half_width = 0.015
            local = np.array([0.0, hy + finger_half_width - 0.004, TIP_BELOW_TCP + 0.005])
            yaw += np.pi / 2
        point = data.xpos[self.receptacle.body] + rot @ local
        return ArmTarget(point, yaw, GRIPPER_CLOSED)

    def _across_port(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Two unit vectors across the insertion axis: first the horizontal one along the
        port's face (the one of the two, for a top port), then the other."""
        axis = self.insertion_axis(data)
        if self.geometry.vertical:
            return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
        along = np.array([-axis[1], axis[0], 0.0]) / np.linalg.norm(axis[:2])
        return along, np.array([0.0, 0.0, 1.0])

    def _part_in_gripper(self, expert: ScriptedExpert) -> bool:
        """Whether the part's grip sits between the right fingers (within 2 cm of the tool)."""
        tool_pos, _ = expert.ik["right"].tool_pose(expert.env.arm_joint_positions("right"))
        return bool(np.linalg.norm(self.part.position(expert.env.data) - tool_pos) < PART_HELD_DISTANCE)

    def _plan(self, expert: ScriptedExpert):
        """Hold the receptacle and take the part (together, or the part first if the
        operator swaps the order), bring the tip in front of the port, push it in, release.
        The operator sets the height above the part and the side the grasp comes from, the
        side of the push's stand-off, the aim and the depth of the push, and whether a push
        that did not go in is tried once more as the expert would."""
        env, data, operator = expert.env, expert.env.data, expert.operator
        g = self.geometry
        swapped = operator.swaps_order()
        clearance = GRASP_CLEARANCE + operator.approach_height()
        left, right = expert.home["left"], expert.home["right"]

        # 1. Left arm: above the hold point, then press down on the receptacle.
        hold = self._hold_target(data)
        hold = ArmTarget(hold.pos, nearest_equivalent_yaw(hold.yaw, left.yaw), hold.gripper)
        # 2. Right arm: open gripper above the part, fingers across the part's width (x).
        part_pos = self.part.position(data)
        # Fingers close across the part's width (its x axis); a round peg is grasped so the
        # gripper already has the yaw it will insert with.  Of the two yaws that grasp
        # alike, take the one that keeps the wrist (joint6) away from its limits through
        # the turn that later aligns the part with the port.
        part_yaw = self._hold_target(data).yaw if g.round_tip else body_yaw(data, self.part.body) + np.pi / 2
        turn = 0.0 if g.vertical else body_yaw(data, self.receptacle.body) - body_yaw(data, self.part.body)
        grip_top = part_pos[2] + g.grip_half[2]
        grasp_z = max(grip_top - 0.012, TIP_BELOW_TCP + 0.003) if not g.vertical else grip_top - 0.012
        # Vertical: the tip clears the receptacle top by 12 mm; side port: 1 cm off the table.
        lift = 2 * g.receptacle_half[2] + 0.012 if g.vertical else 0.01
        port = data.site_xpos[self.port_site]
        best = None
        for candidate in (part_yaw - np.pi, part_yaw, part_yaw + np.pi):
            above = ArmTarget(np.array([part_pos[0], part_pos[1], grasp_z + clearance]), candidate, GRIPPER_OPEN)
            lifted = above.moved(dz=lift - clearance)
            at_port = ArmTarget(np.array([port[0], port[1], lifted.pos[2]]), candidate + turn, GRIPPER_CLOSED)
            margin = expert.wrist_margin("right", [above, lifted, at_port])
            if best is None or margin > best[0]:
                best = (margin, candidate)
        above_part = ArmTarget(np.array([part_pos[0], part_pos[1], grasp_z + clearance]), best[1], GRIPPER_OPEN)
        approach_part = above_part.moved(*operator.approach_side())
        grasp = above_part.moved(dz=-clearance, gripper=GRIPPER_CLOSED)
        # 3. Lift the part just clear of the table (or of the receptacle, when vertical).
        lifted = above_part.moved(dz=-clearance + lift, gripper=GRIPPER_CLOSED)
        if swapped:  # the part first; the left arm sets off once the fingers close
            yield Segment(40, right=approach_part)
            yield Segment(25, right=above_part.moved(dz=-clearance))
            yield Segment(20, left=hold.moved(dz=0.04), right=grasp)
            yield Segment(25, left=hold, right=lifted)
        else:
            yield Segment(40, left=hold.moved(dz=0.04), right=approach_part)
            yield Segment(25, left=hold, right=above_part.moved(dz=-clearance))
            yield Segment(20, right=grasp)
            yield Segment(25, right=lifted)
        if not self._part_in_gripper(expert):
            # The part was missed (the peg, standing on its round nose, can topple before
            # the grasp).  Aiming a part it does not hold at the port would send the right
            # arm anywhere, into the left arm too: both arms go home instead.
            yield Segment(30, right=lifted.moved(dz=0.04))
            yield Segment(40, left=left, right=right)
            return

        # 4. Measure the grasp, then bring the tip in front of the port, aligned with it (off
        # its axis by the operator's side, then by its aim).
        across = self._across_port(data)
        side = operator.approach_side(across=across[0])
        aim = operator.aim_error(across=across)
        depth = g.hole_depth * PUSH_DEPTH + operator.depth()

        def aligned(standoff: float, offset: np.ndarray = ON_AXIS):
            def goal() -> ArmTarget:
                tool_pos, tool_rot = expert.ik["right"].tool_pose(env.arm_joint_positions("right"))
                tool_yaw = float(np.arctan2(tool_rot[1, 0], tool_rot[0, 0]))
                tip_in_tool = tool_rot.T @ (data.site_xpos[self.tip_site] - tool_pos)
                axis_in_tool = tool_rot.T @ self.part_axis(data)
                port_axis = self.insertion_axis(data)
                yaw = tool_yaw
                if not g.vertical:
                    world_axis = tool_rot @ axis_in_tool
                    turn = np.arctan2(port_axis[1], port_axis[0]) - np.arctan2(world_axis[1], world_axis[0])
                    yaw = tool_yaw + float(np.arctan2(np.sin(turn), np.cos(turn)))
                # The same heading as the current command, not one full turn away.
                yaw = nearest_equivalent_yaw(yaw, expert.commanded["right"].yaw, period=2 * np.pi)
                target_tip = data.site_xpos[self.port_site] + standoff * port_axis + offset
                pos = target_tip - tool_down_rotation(yaw) @ tip_in_tool
                return ArmTarget(pos, yaw, GRIPPER_CLOSED)

            return goal

        yield Segment(45, right=aligned(-0.015, side))
        yield Segment(15, right=aligned(-0.006, aim))
        # 5. Push in along the port axis, slowly.
        yield Segment(45, right=aligned(depth, aim))
        yield Segment(15)
        if not self.is_success(env.model, data) and operator.corrects():
            yield Segment(15, right=aligned(-0.006))
            yield Segment(45, right=aligned(g.hole_depth * PUSH_DEPTH))
            yield Segment(15)
        # 6. Release and retreat.
        yield Segment(15, right=lambda: expert.commanded["right"].moved(gripper=GRIPPER_OPEN))
        yield Segment(30, left=left, right=lambda: expert.commanded["right"].moved(dz=0.04))
