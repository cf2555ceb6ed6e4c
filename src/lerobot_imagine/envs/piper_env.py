"""The dual-arm PIPER simulator as a gymnasium environment.

Two AgileX PIPER arms stand side by side at the back of a table (left arm at y = +0.22 m,
right arm at y = -0.22 m, both facing +x) and work on one of four contact-rich tasks:
``SocketPlugIn``, ``PressButton``, ``USBPlugIn`` and ``PegInHole`` (``envs.tasks``).

Control runs at 30 Hz; each control step integrates 20 physics steps of 1/600 s.

Action space
    ``Box(14,)`` float32: absolute joint-position targets, left arm then right arm, each
    ``joint1..joint6`` (rad) then the gripper opening (m, 0 closed .. 0.035 open, per
    finger).  Targets outside a joint's range are clipped to it; ``info["action_clipped"]``
    says whether that happened.  An action of the wrong shape, a non-real dtype, or with
    NaN/inf entries raises ``ValueError`` before anything changes, so the episode can go on.

Observation space (``Dict``)
    ``pixels``: ``{camera: uint8 (H, W, 3)}`` for each observed camera among
    ``left_wrist``, ``right_wrist``, ``top`` (absent when ``cameras=()``); only observed
    cameras are rendered.
    ``agent_pos``: ``(14,)`` float32 joint positions, ordered like the action, within the
    joint ranges (MuJoCo's soft limits let a joint sit a fraction of a millimetre past its
    range; the reading is clipped to it, so it stays in the declared space).
    ``torque``: ``(14,)`` float32 actuator efforts, ordered and named like the action
    (``TORQUE_NAMES``): N·m for the 12 hinges, N for the 2 grippers.  The efforts include
    the gravity holding torque, as a real PIPER's effort reading does (the servos, not
    the physics, hold the arm up), plus every contact force the servos resist.  Force
    limits: ±12 N·m for joints 1-3, ±8 N·m for joint 4, ±4 N·m for joints 5-6, ±40 N for
    the gripper.

Episode end
    ``terminated`` on success (``info["is_success"]``) or on a severe failure
    (``info["is_severe_failure"]``, ``info["failure"]`` names it): an object pushed off the
    table or out of reach, a contact force above the task's damage threshold, or a
    numerically unstable simulation.  Time-outs truncate (``TimeLimit`` from the gym
    registration, ``max_episode_steps`` per task).  ``info["progress"]`` says how far the
    task has got (``Task.progress``: PressButton each button's travel in mm and whether it
    latched, the insertion tasks the tip's depth in the port), to see where an episode stopped.

Reward
    1.0 on the step that succeeds, else 0.0.  The RL side shapes its own rewards from
    ``is_success`` / ``is_severe_failure``.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from .ik import ARM_JOINTS
from .operators import DEFAULT_OPERATOR, Operator
from .scene import ARM_SIDES, CONTROL_HZ, SUBSTEPS, build_workcell_spec
from .tasks import TASKS, make_task

CAMERAS = ("left_wrist", "right_wrist", "top")
#: Joint names in action/observation order.
JOINT_NAMES = tuple(f"{side}_{joint}" for side in ARM_SIDES for joint in (*ARM_JOINTS, "gripper"))
TORQUE_NAMES = tuple(f"{name}.effort" for name in JOINT_NAMES)
#: Arm pose at reset: tool 10 cm above the table, 20 cm in front of the base, pointing down.
HOME_ARM = (0.0, 1.3535, -0.7914, 0.0, 1.0959, 0.0)
HOME_GRIPPER = 0.035
#: Everything MuJoCo integrates from: time, qpos, qvel, act, the solver's warm start,
#: ctrl, applied forces, mocap and equality states.
_PHYSICS_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


@dataclass(frozen=True)
class SimSnapshot:
    """The full state of a :class:`PiperEnv` episode (``PiperEnv.snapshot``): restoring it
    makes the same actions give the same observations, bit for bit."""

    #: ``mj_getState(..., mjSTATE_INTEGRATION)``.
    physics: np.ndarray
    #: Model fields the tasks change during an episode (a latched button's spring and colour).
    qpos_spring: np.ndarray
    geom_rgba: np.ndarray
    #: The task's own attributes (which buttons are latched, ...).
    task_state: dict
    start_positions: dict
    diverged: bool
    #: ``np_random``'s bit-generator state.
    rng_state: dict


class PiperEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_HZ}

    def __init__(
        self,
        task: str = "PressButton",
        cameras: Sequence[str] = CAMERAS,
        observation_height: int = 128,
        observation_width: int = 128,
        render_mode: str | None = "rgb_array",
        render_height: int = 240,
        render_width: int = 320,
    ):
        super().__init__()
        if isinstance(cameras, str):
            cameras = [c for c in cameras.split(",") if c]
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"Unknown camera(s) {unknown}; the PIPER sim has {list(CAMERAS)}.")
        if observation_height < 1 or observation_width < 1:
            raise ValueError(f"Camera images must be at least 1 pixel, got observation_height={observation_height}, "
                             f"observation_width={observation_width}.")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}.")
        self.task = make_task(task)
        self.cameras = tuple(dict.fromkeys(cameras))
        self.render_mode = render_mode
        self.task_description = self.task.description

        spec = build_workcell_spec()
        self.task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self._spring_defaults = self.model.qpos_spring.copy()

        actuators = [self.model.actuator(name) for name in JOINT_NAMES]
        self._ctrl_low = np.array([a.ctrlrange[0] for a in actuators])
        self._ctrl_high = np.array([a.ctrlrange[1] for a in actuators])
        joints = [self.model.joint(name) for name in JOINT_NAMES]
        self._qpos_adr = np.array([j.qposadr[0] for j in joints])
        self._dof_adr = np.array([j.dofadr[0] for j in joints])
        self._effort_limit = self.model.jnt_actfrcrange[[j.id for j in joints], 1].copy()
        self._home = np.array([*HOME_ARM, HOME_GRIPPER] * 2)

        self.action_space = gym.spaces.Box(
            self._ctrl_low.astype(np.float32), self._ctrl_high.astype(np.float32), dtype=np.float32
        )
        spaces: dict[str, gym.Space] = {}
        if self.cameras:
            shape = (observation_height, observation_width, 3)
            spaces["pixels"] = gym.spaces.Dict(
                {cam: gym.spaces.Box(0, 255, shape, dtype=np.uint8) for cam in self.cameras}
            )
        spaces["agent_pos"] = gym.spaces.Box(
            self._ctrl_low.astype(np.float32), self._ctrl_high.astype(np.float32), dtype=np.float32
        )
        spaces["torque"] = gym.spaces.Box(
            -self._effort_limit.astype(np.float32), self._effort_limit.astype(np.float32), dtype=np.float32
        )
        self.observation_space = gym.spaces.Dict(spaces)

        self._observation_size = (observation_height, observation_width)
        self._render_size = (render_height, render_width)
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._start_positions: dict[str, np.ndarray] = {}
        self._diverged = False

    # -- helpers the experts and teleoperators use --------------------------------------
    def arm_joint_positions(self, side: str) -> np.ndarray:
        offset = ARM_SIDES.index(side) * 7
        return self.data.qpos[self._qpos_adr[offset : offset + 6]].copy()

    def gripper_opening(self, side: str) -> float:
        return float(self.data.qpos[self._qpos_adr[ARM_SIDES.index(side) * 7 + 6]])

    def make_expert(self, expert_noise: float = 0.0, seed: int | None = None, operator: str = DEFAULT_OPERATOR,
                    **options):
        """The task's scripted expert for the episode that was just reset.

        ``operator`` names the profile it acts as (``envs.operators.OPERATORS``; the default
        is the scripted expert itself), its deviations drawn from a generator of ``seed``.
        ``options`` are the task's own expert options (``Task.expert_options``, e.g.
        PressButton's ``press_depth_mm``); an option the task does not have is refused.
        """
        self.task.check_expert_options(options)
        return self.task.make_expert(self, expert_noise, np.random.default_rng(seed),
                                     Operator.for_episode(operator, seed), **options)

    # -- gym API ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        mujoco.mj_resetData(self.model, self.data)
        self.model.qpos_spring[:] = self._spring_defaults
        self.data.qpos[self._qpos_adr] = self._home
        self.data.ctrl[:] = self._home
        self.task.reset(self.model, self.data, self.np_random)
        mujoco.mj_forward(self.model, self.data)
        self._start_positions = {obj.name: obj.position(self.data) for obj in self.task.objects()}
        return self._get_obs(), self._info(action_clipped=False, failure=None)

    def step(self, action):
        target = self._validate_action(action)
        clipped = np.clip(target, self._ctrl_low, self._ctrl_high)
        self.data.ctrl[:] = clipped
        unstable_before = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        mujoco.mj_step(self.model, self.data, nstep=SUBSTEPS)
        # MuJoCo resets the state when accelerations blow up; its warning counter tells.
        self._diverged = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > unstable_before
        # Sensors and poses after mj_step belong to the state before the last integration;
        # one forward pass makes the observation match the returned state.
        mujoco.mj_forward(self.model, self.data)
        self.task.after_control_step(self.model, self.data)

        failure = self._severe_failure()
        success = failure is None and self.task.is_success(self.model, self.data)
        observation = self._get_obs() if failure != "simulation unstable" else self._safe_obs()
        info = self._info(action_clipped=bool(np.any(np.abs(clipped - target) > 1e-6)), failure=failure, success=success)
        return observation, float(success), success or failure is not None, False, info

    def snapshot(self) -> SimSnapshot:
        """The episode's full state now, for :meth:`restore` (branching from one state)."""
        physics = np.empty(mujoco.mj_stateSize(self.model, _PHYSICS_STATE))
        mujoco.mj_getState(self.model, self.data, physics, _PHYSICS_STATE)
        return SimSnapshot(
            physics=physics, qpos_spring=self.model.qpos_spring.copy(), geom_rgba=self.model.geom_rgba.copy(),
            task_state=copy.deepcopy(vars(self.task)), start_positions=copy.deepcopy(self._start_positions),
            diverged=self._diverged, rng_state=copy.deepcopy(self.np_random.bit_generator.state),
        )

    def restore(self, snapshot: SimSnapshot):
        """Put the episode back into ``snapshot``'s state; returns (observation, info) like
        ``reset``.  A time limit around the env keeps its own step count."""
        if not isinstance(snapshot, SimSnapshot):
            raise TypeError(f"restore takes a SimSnapshot from PiperEnv.snapshot(), got {type(snapshot).__name__}.")
        if snapshot.physics.shape != (mujoco.mj_stateSize(self.model, _PHYSICS_STATE),):
            raise ValueError(f"The snapshot's physics state has shape {snapshot.physics.shape}; this "
                             f"{self.task.name} env expects ({mujoco.mj_stateSize(self.model, _PHYSICS_STATE)},): "
                             f"it was taken from another task.")
        mujoco.mj_setState(self.model, self.data, snapshot.physics, _PHYSICS_STATE)
        self.model.qpos_spring[:] = snapshot.qpos_spring
        self.model.geom_rgba[:] = snapshot.geom_rgba
        vars(self.task).update(copy.deepcopy(snapshot.task_state))
        self._start_positions = copy.deepcopy(snapshot.start_positions)
        self._diverged = snapshot.diverged
        self.np_random.bit_generator.state = copy.deepcopy(snapshot.rng_state)
        mujoco.mj_forward(self.model, self.data)
        return self._get_obs(), self._info(action_clipped=False, failure=None)

    def render(self):
        if self.render_mode is None:
            return None
        return self._render_camera("overview", self._render_size)

    def close(self):
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()

    # -- internals -------------------------------------------------------------------------
    def _validate_action(self, action) -> np.ndarray:
        array = np.asarray(action)
        if array.shape != (len(JOINT_NAMES),):
            raise ValueError(
                f"PIPER action must have shape ({len(JOINT_NAMES)},) (joint targets {list(JOINT_NAMES)}), "
                f"got shape {array.shape}."
            )
        if not (np.issubdtype(array.dtype, np.floating) or np.issubdtype(array.dtype, np.integer)):
            raise ValueError(f"PIPER action must be a real-valued array (float32 preferred), got dtype {array.dtype}.")
        array = array.astype(np.float64)
        if not np.all(np.isfinite(array)):
            bad = [JOINT_NAMES[i] for i in np.flatnonzero(~np.isfinite(array))]
            raise ValueError(f"PIPER action has NaN or inf targets for {bad}; the step was not taken.")
        return array

    def _get_obs(self) -> dict:
        obs: dict = {}
        if self.cameras:
            obs["pixels"] = {cam: self._render_camera(cam, self._observation_size) for cam in self.cameras}
        # MuJoCo's joint limits are soft (a closed gripper sits a fraction of a millimetre
        # past its range), so the reading is clipped to the declared range.
        obs["agent_pos"] = np.clip(self.data.qpos[self._qpos_adr], self._ctrl_low, self._ctrl_high).astype(np.float32)
        obs["torque"] = np.clip(self.data.qfrc_actuator[self._dof_adr], -self._effort_limit, self._effort_limit).astype(
            np.float32
        )
        return obs

    def _safe_obs(self) -> dict:
        """A finite (all-zero) observation for the absorbing step of an unstable simulation."""
        obs: dict = {}
        if self.cameras:
            obs["pixels"] = {cam: np.zeros(space.shape, np.uint8) for cam, space in self.observation_space["pixels"].items()}
        obs["agent_pos"] = np.zeros(len(JOINT_NAMES), dtype=np.float32)
        obs["torque"] = np.zeros(len(JOINT_NAMES), dtype=np.float32)
        return obs

    def _render_camera(self, camera: str, size: tuple[int, int]) -> np.ndarray:
        renderer = self._renderers.get(size)
        if renderer is None:
            renderer = self._renderers[size] = mujoco.Renderer(self.model, *size)
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def _max_contact_force(self) -> float:
        force = np.zeros(6)
        peak = 0.0
        for i in range(self.data.ncon):
            mujoco.mj_contactForce(self.model, self.data, i, force)
            peak = max(peak, abs(force[0]))
        return peak

    def _severe_failure(self) -> str | None:
        if self._diverged or not (np.all(np.isfinite(self.data.qpos)) and np.all(np.isfinite(self.data.qvel))):
            return "simulation unstable"
        if np.abs(self.data.qvel).max() > 100.0:
            return "simulation unstable"
        peak = self._max_contact_force()
        if peak > self.task.damage_force:
            return f"contact force {peak:.0f} N above the {self.task.damage_force:.0f} N damage threshold"
        return self.task.severe_failure(self.model, self.data, self._start_positions)

    def _info(self, action_clipped: bool, failure: str | None, success: bool = False) -> dict:
        return {
            "is_success": bool(success),
            "is_severe_failure": failure is not None,
            "failure": failure or "",
            "action_clipped": action_clipped,
            "task": self.task.name,
            "progress": self.task.progress(self.model, self.data),
        }


__all__ = ["CAMERAS", "JOINT_NAMES", "PiperEnv", "TASKS", "TORQUE_NAMES"]
