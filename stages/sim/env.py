"""The environment that collect and evaluate share: a task's world, the follower, the cameras.

The follower is driven through the action contract of :mod:`stages.sim.command`: commands
``a_k`` at the policy ticks ``t_k = k / rate_hz``, each reached one period later along the
:class:`~stages.sim.command.CommandInterpolator` reference. Teleoperation
(:mod:`stages.sim.teleop`) sends the leader's joints through :meth:`Env.send` and
:meth:`Env.tick`; a policy sends its actions through :meth:`Env.step`. Observations use the
HDF5 key names of :mod:`stages.data.schema`, so what the policy sees in evaluation is computed
exactly as what it was trained on. What the env needs of a task is :class:`EnvTask`
(``stages.tasks.base.Task`` implements it).
"""

from __future__ import annotations

from typing import Any, Protocol

import mujoco
import numpy as np

from stages.common import seeds
from stages.sim import command, scene
from stages.sim.clocks import (
    CAMERA_RATE_HZ,
    CAMERA_SIZE_PX,
    POLICY_RATE_HZ,
    last_camera_tick,
    ticks_per_period,
)
from stages.sim.follower import Follower
from stages.sim.kinematics import Kinematics, quat_z
from stages.sim.robot import NQ_ARM, Payload


class EnvTask(Protocol):
    """What :class:`Env` and the teleoperation loop need of a task."""

    name: str
    instruction: str
    payload: Payload | None  # the rigid tool in the gripper, modelled in Pinocchio and MuJoCo
    max_duration_s: float  # [s] an episode's time limit
    feedback_gain: float  # [-] share of the follower's tau_ext replayed on the leader

    def add_objects(self, spec: Any, variant: str) -> None:
        """Add the task's bodies to the scene's ``MjSpec`` (and change its options)."""

    def add_tool(self, robot_spec: Any, variant: str) -> None:
        """Add non-rigid tool parts to the robot's ``panda_hand_tcp`` body."""

    def reset(self, env: Env, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """Randomise the scene and set ``env.state``; the arm's start (q (7,), finger [m])."""

    def on_tick(self, env: Env) -> None:
        """After every physics step."""

    def success(self, env: Env) -> bool:
        """The task's own check on the simulation state."""

    def metrics(self, env: Env) -> dict[str, float]:
        """Task quantities for the trial record."""

    def object_pose(self, env: Env) -> tuple[np.ndarray, np.ndarray]:
        """(W_p (3,), W_R (3, 3)) of the object the task acts on: privileged state."""


class Env:
    """One task world at 1 kHz. ``reset(seed)`` then ``step(action)`` once a policy tick.

    rate_hz: the command (= policy) rate of the action contract; camera_size: rendered pixels;
    render: False for rollouts that never look (oracles), which then carry no images.
    """

    def __init__(self, task: EnvTask, variant: str = "nominal", camera_size: int = CAMERA_SIZE_PX,
                 render: bool = True, rate_hz: float = POLICY_RATE_HZ):
        self.task, self.variant, self.camera_size = task, variant, camera_size
        self.model = scene.build_model(task.payload, lambda spec: task.add_objects(spec, variant),
                                       lambda spec: task.add_tool(spec, variant))
        self.follower = Follower(self.model, task.payload)
        self.kinematics = Kinematics(self.follower.pin_model)
        self.renderer = scene.Renderer(self.model, camera_size) if render else None
        self.dt_s = float(self.model.opt.timestep)
        self.rate_hz = float(rate_hz)
        self.period_ticks = ticks_per_period(self.rate_hz, self.dt_s)
        self.reference = command.CommandInterpolator(self.period_ticks, self.dt_s)
        self.state: Any = {}  # the task's episode state (its EpisodeState, set at reset)
        self.ticks = 0  # physics steps since the reset
        self.peak_force_n = 0.0
        self.command = np.zeros(NQ_ARM + 1)  # the last command sent: q_d (7), finger (1)
        self._frames: dict[str, np.ndarray] = {}
        self._frame_tick = -1

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def data(self):
        return self.follower.data

    @property
    def time_s(self) -> float:
        """[s] since the reset (ticks × dt, no accumulated rounding)."""
        return self.ticks * self.dt_s

    def reset(self, seed: int, split: str = "eval") -> dict[str, np.ndarray]:
        """Randomise the scene from ``seed`` of ``split`` ("train" for demonstrations, "eval"
        for rollouts: disjoint streams, see :mod:`stages.common.seeds`) and place the arm at rest.
        Returns the observation o_0."""
        mujoco.mj_resetData(self.model, self.data)
        self.state = {}
        q0, finger = self.task.reset(self, seeds.rng(split, seed))
        self.follower.reset(q0, finger)
        self.reference.reset(q0)
        self.command = np.r_[q0, finger].astype(np.float64)
        self.ticks = 0
        self.peak_force_n = 0.0
        self._frames, self._frame_tick = {}, -1
        if self.renderer is not None:
            self.render_frame()
        return self.observe()

    def place_mocap(self, body: str, W_p: np.ndarray, yaw: float = 0.0, *,
                    W_R: np.ndarray | None = None) -> None:
        """Put the mocap body ``body`` at ``W_p`` [m], turned by ``yaw`` [rad] about world z
        or, when given, to the orientation ``W_R`` (3, 3)."""
        mocap = self.model.body(body).mocapid[0]
        self.data.mocap_pos[mocap] = W_p
        if W_R is None:
            self.data.mocap_quat[mocap] = quat_z(yaw)
        else:
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(W_R, dtype=float).reshape(-1))
            self.data.mocap_quat[mocap] = quat

    # the action contract -----------------------------------------------------------------
    def send(self, action: np.ndarray) -> None:
        """Send the command a_k (8,) at the policy tick t_k = now: joint targets [rad] reached
        at t_{k+1}, the finger opening [m] from now on. ValueError off a policy tick."""
        if self.ticks % self.period_ticks:
            raise ValueError(f"commands go on policy ticks (every {self.period_ticks} steps); "
                             f"now is step {self.ticks}")
        action = np.asarray(action, dtype=np.float64)
        self.reference.command(action[:NQ_ARM])
        self.command = action[: NQ_ARM + 1].copy()

    def tick(self) -> None:
        """One physics step of the follower along the reference."""
        q_r, qd_r, qdd_r = self.reference.next()
        self.follower.step(q_r, qd_r, qdd_r, float(self.command[NQ_ARM]))
        self.ticks += 1
        self.task.on_tick(self)

    def step(self, action: np.ndarray, look: bool = True) -> dict[str, np.ndarray]:
        """Send ``action`` (8,) and run one policy period; the observation at t_{k+1}.

        ``look`` False: the caller will not look at this observation's images (a rollout
        between re-plans), so the camera frame of this period is not rendered, unless it is
        the one a later observation holds (the next period has no camera tick of its own),
        and the observation carries no images. Every observation that is looked at has the
        very frame it would have had: rendering reads the state and never changes it."""
        self.send(action)
        end = self.ticks + self.period_ticks
        frame_at = -1
        if self.renderer is not None:
            frame_at = last_camera_tick(end, CAMERA_RATE_HZ, self.dt_s)
            held = last_camera_tick(end + self.period_ticks, CAMERA_RATE_HZ, self.dt_s) <= end
            if not (look or held):
                frame_at = -1
        for _ in range(self.period_ticks):
            self.tick()
            if self.ticks == frame_at:
                self.render_frame()
        return self.observe(images=look)

    def move(self, action: np.ndarray, duration_s: float) -> dict[str, np.ndarray]:
        """Go to ``action`` (8,) along a minimum-jerk ramp of commands over ``duration_s``, then
        one more period at it (for scripted checks and tests); the last observation."""
        start, goal = self.command.copy(), np.asarray(action, dtype=np.float64)
        n = max(1, round(duration_s * self.rate_hz))
        obs = None
        for i in range(1, n + 2):
            s = min(1.0, i / n)
            s = s * s * s * (10 - 15 * s + 6 * s * s)
            obs = self.step(np.r_[start[:NQ_ARM] + s * (goal[:NQ_ARM] - start[:NQ_ARM]),
                                  goal[NQ_ARM]])
        assert obs is not None  # n + 1 >= 2 steps
        return obs

    # observations --------------------------------------------------------------------------
    def camera_due(self) -> bool:
        """Whether a camera frame falls on the current step (cameras at ``CAMERA_RATE_HZ``)."""
        return last_camera_tick(self.ticks, CAMERA_RATE_HZ, self.dt_s) == self.ticks

    def render_frame(self) -> dict[str, np.ndarray]:
        """Render both cameras now; they are the observation's images until the next frame."""
        self._frames = self.renderer.render(self.data) if self.renderer is not None else {}
        self._frame_tick = self.ticks
        return self._frames

    def lowdim(self) -> dict[str, np.ndarray]:
        """The low-dimensional observations (float32), named as in the HDF5 file."""
        f = self.follower
        q, qd = f.q, f.qd
        return {
            "robot0_joint_pos": q[:NQ_ARM].astype(np.float32),
            "robot0_joint_vel": qd[:NQ_ARM].astype(np.float32),
            "robot0_joint_torque": f.tau.astype(np.float32),
            "robot0_tau_ext": f.tau_ext.astype(np.float32),
            "robot0_gripper_qpos": q[NQ_ARM:].astype(np.float32),
            "robot0_eef_pos": f.tcp_pos.astype(np.float32),
            "privileged_object_pose": self.object_pose_tcp(),
        }

    def object_pose_tcp(self) -> np.ndarray:
        """The task object's pose in the tcp frame, float32 (9,): position [m] (3) and the
        first two columns of the rotation (6). Privileged: no sensor of the real rig gives it."""
        W_p, W_R = self.task.object_pose(self)
        R = self.follower.tcp_rot
        p = R.T @ (np.asarray(W_p) - self.follower.tcp_pos)
        rot = R.T @ np.asarray(W_R)
        return np.r_[p, rot[:, 0], rot[:, 1]].astype(np.float32)

    def observe(self, images: bool = True) -> dict[str, np.ndarray]:
        """Low-dim observations plus (``images``) each camera's latest frame (keys
        ``<camera>_image``)."""
        obs = self.lowdim()
        for name, frame in (self._frames.items() if images else ()):
            obs[f"{name}_image"] = frame
        return obs

    def success(self) -> bool:
        return bool(self.task.success(self))

    def metrics(self) -> dict[str, float]:
        return {"time_s": self.time_s, "peak_force_n": self.peak_force_n,
                **self.task.metrics(self)}

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
