"""The environment that collect and evaluate share: a task's world, the follower, the cameras.

Observations use the HDF5 key names of :mod:`stages.data.schema` (DESIGN.md), so what the
policy sees in evaluation is computed exactly as what it was trained on.
"""

from __future__ import annotations

import mujoco
import numpy as np

from stages import seeds, world
from stages.kinematics import Kinematics, quat_z
from stages.robot import NQ_ARM
from stages.sim import Follower
from stages.tasks.base import Task


class Env:
    """One task world at 1 kHz. ``reset(seed)`` then ``step(action, duration_s)``."""

    def __init__(self, task: Task, variant: str = "nominal", camera_size: int = 128,
                 render: bool = True):
        self.task, self.variant, self.camera_size = task, variant, camera_size
        self.model = world.build_model(task.payload, lambda spec: task.add_objects(spec, variant),
                                       lambda spec: task.add_tool(spec, variant))
        self.follower = Follower(self.model, task.payload)
        self.kinematics = Kinematics(self.follower.pin_model)
        self.renderer = world.Renderer(self.model, camera_size) if render else None
        self.dt_s = float(self.model.opt.timestep)
        self.state: dict = {}
        self.time_s = 0.0
        self.peak_force_n = 0.0
        self._q_des = np.zeros(NQ_ARM)
        self._finger_des = 0.0

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def data(self):
        return self.follower.data

    def reset(self, seed: int, split: str = "eval") -> dict[str, np.ndarray]:
        """Randomise the scene from ``seed`` of ``split`` ("train" for demonstrations, "eval"
        for rollouts: disjoint streams, see :mod:`stages.seeds`) and place the arm at rest.
        Returns the observation."""
        import mujoco

        mujoco.mj_resetData(self.model, self.data)
        self.state = {}
        q0, finger = self.task.reset(self, seeds.rng(split, seed))
        self.follower.reset(q0, finger)
        self._q_des, self._finger_des = q0.copy(), finger
        self.time_s = 0.0
        self.peak_force_n = 0.0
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

    def tick(self, q_des: np.ndarray, qd_des: np.ndarray, qdd_des: np.ndarray,
             finger_m: float) -> None:
        """One 1 kHz step of the follower toward the joint targets (7,)."""
        self.follower.step(q_des, qd_des, qdd_des, finger_m)
        self.time_s += self.dt_s
        self.task.on_tick(self)

    def step(self, action: np.ndarray, duration_s: float) -> dict[str, np.ndarray]:
        """Move the joint target linearly from the last one to ``action[:7]`` over ``duration_s``.

        action: (8,) joint targets [rad] and finger opening [m], as in the dataset's actions.
        """
        n = max(1, round(duration_s / self.dt_s))
        start, goal = self._q_des, np.asarray(action[:NQ_ARM], dtype=float)
        qd_des = (goal - start) / (n * self.dt_s)
        zero = np.zeros(NQ_ARM)
        for i in range(1, n + 1):
            self.tick(start + (goal - start) * (i / n), qd_des, zero, float(action[NQ_ARM]))
        self._q_des, self._finger_des = goal, float(action[NQ_ARM])
        return self.observe()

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
        }

    def render(self) -> dict[str, np.ndarray]:
        """Camera frames ``{camera name: uint8 (S, S, 3)}``; empty when rendering is off."""
        return self.renderer.render(self.data) if self.renderer is not None else {}

    def observe(self) -> dict[str, np.ndarray]:
        """Low-dim observations plus both camera images (keys ``<camera>_image``)."""
        obs = self.lowdim()
        for name, frame in self.render().items():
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
