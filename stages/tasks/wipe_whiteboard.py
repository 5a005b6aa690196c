"""Wipe a whiteboard: a compliant eraser pad, a marked area of dirt on a board.

The board is a thin box, flat (nominal) or tilted 10-20 deg on a wedge (``ood-task``); its
marked area a grid of non-colliding dark boxes (cylinders render 10x slower). The eraser is a rigid holder in the gripper (a payload) and
a felt pad below it on a slide joint along the tcp z axis (3000 N/m, 30 N s/m; a rigid pad gives
20 +- 18 N), added in ``add_tool``. A cell is wiped when the pad presses on the board
above ``CLEAR_N`` (MuJoCo contact ground truth) with its face within ``CLEAR_GAP_M`` of the cell
(:meth:`WipeWhiteboard.on_force`); success: 90% of the area wiped.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from stages.sim import scene
from stages.sim.contact import normal_force
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN, rot_y, rot_z, slerp
from stages.sim.robot import Payload
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.base import EpisodeState, Task
from stages.tasks.operator import DT_S, ScriptedOperator, clipped_normal

BOARD_HALF_M = (0.15, 0.19, 0.008)  # [m] half extents of the board plate (x, y, thickness)
AREA_HALF_M = (0.07, 0.09)  # [m] half extents of the marked area on the board (board frame)
CELL_M = 0.02  # [m] side of one dirt cell (each box costs render time: ~20 us a camera)
HOLDER_HALF_M = (0.012, 0.02, 0.018)  # [m] the eraser's handle, tcp frame (slim: the wrist camera)
PAD_HALF_M = (0.04, 0.025, 0.007)  # [m] the felt pad, tcp frame
PAD_CENTRE_M = HOLDER_HALF_M[2] + 0.002 + PAD_HALF_M[2]  # [m] along the tcp z axis, at rest
PAD_FACE_M = PAD_CENTRE_M + PAD_HALF_M[2]  # [m] the pad's face along the tcp z axis, at rest
PAD_STIFFNESS, PAD_DAMPING = 3000.0, 30.0  # [N/m], [N s/m] of the pad's slide joint
PAD_TILT_STIFFNESS, PAD_TILT_DAMPING = 1.5, 0.02  # [N m/rad], [N m s/rad]: two soft hinges
PAD_MASS_KG = 0.03
CLEAR_N = 6.0  # [N] pad normal force that wipes the dirt under it
CLEAR_GAP_M = 0.001  # [m] the pad's face must be this close to the board at a cell
CLEAR_EVERY = 5  # [ticks] how often the wiping physics runs
SUCCESS_COVERAGE = 0.9
TILT_RANGE_RAD = (np.deg2rad(10.0), np.deg2rad(20.0))  # ood-task: the board on a wedge
DIRT_RGB = (0.12, 0.1, 0.3)
HOLDER = Payload("eraser", HOLDER_HALF_M, 0.0, 0.08, rgba=(0.15, 0.25, 0.6, 1.0))
FINGER_M = HOLDER_HALF_M[1] - 0.001  # [m] per finger: holding the holder


def _cells() -> np.ndarray:
    """Centres of the dirt cells in the marked area's frame [m], shape (N, 2)."""
    nx, ny = round(2 * AREA_HALF_M[0] / CELL_M), round(2 * AREA_HALF_M[1] / CELL_M)
    xs = (np.arange(nx) + 0.5) * CELL_M - AREA_HALF_M[0]
    ys = (np.arange(ny) + 0.5) * CELL_M - AREA_HALF_M[1]
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)


CELLS = _cells()


def board_rotation(yaw: float, tilt: float) -> np.ndarray:
    """W_R_board: yaw about z, then the far edge (+x) raised by ``tilt`` [rad] (faces the robot)."""
    return rot_z(yaw) @ rot_y(-tilt)


@dataclass
class BoardState(EpisodeState):  # pos: the centre of the board's top face
    rot: np.ndarray  # W_R_board (3, 3)
    tilt: float  # [rad] 0 on the table, 10-20 deg on the wedge (ood-task)
    area_xy: np.ndarray  # [m] the marked area's centre on the board (board frame)
    cleared: np.ndarray  # bool (len(CELLS),): the cells wiped so far


class WipeWhiteboard(Task[BoardState]):
    # scene ---------------------------------------------------------------------------------
    def add_objects(self, spec, variant: str) -> None:
        box = mujoco.mjtGeom.mjGEOM_BOX
        board = spec.worldbody.add_body(name="board", mocap=True)  # frame: centre of the top face
        board.add_geom(name="board_plate", type=box, pos=[0.0, 0.0, -BOARD_HALF_M[2]],
                       size=list(BOARD_HALF_M), rgba=[0.93, 0.94, 0.95, 1.0],
                       contype=scene.WORLD_CONTYPE, conaffinity=scene.WORLD_CONTYPE,
                       solref=[0.004, 1.0], friction=[0.3, 0.005, 0.0001])
        half = CELL_M / 2
        for i, (x, y) in enumerate(CELLS):
            board.add_geom(name=f"dirt{i}", type=box, pos=[x, y, 0.0003],
                           size=[half, half, 0.0003], rgba=[*DIRT_RGB, 1.0], contype=0,
                           conaffinity=0, group=2, density=0.0)
        if variant == "ood-task":
            wedge = spec.worldbody.add_body(name="wedge", mocap=True)
            wedge.add_geom(name="wedge_block", type=box, size=[0.03, BOARD_HALF_M[1], 0.05],
                           rgba=[0.45, 0.3, 0.18, 1.0], contype=0, conaffinity=0)

    def add_tool(self, robot_spec, variant: str) -> None:
        tcp = robot_spec.body("panda_hand_tcp")
        pad = tcp.add_body(name="pad", pos=[0.0, 0.0, PAD_CENTRE_M])
        pad.mass = PAD_MASS_KG
        pad.inertia = Payload("pad", PAD_HALF_M, 0.0, PAD_MASS_KG).inertia_diag()
        pad.explicitinertial = True
        pad.add_joint(name="pad_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0.0, 0.0, 1.0],
                      stiffness=PAD_STIFFNESS, damping=PAD_DAMPING, range=[-0.012, 0.004],
                      limited=1)
        for name, axis in (("pad_roll", [1.0, 0.0, 0.0]), ("pad_pitch", [0.0, 1.0, 0.0])):
            pad.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis,
                          stiffness=PAD_TILT_STIFFNESS, damping=PAD_TILT_DAMPING,
                          armature=1e-4, range=[-0.25, 0.25], limited=1)
        pad.add_geom(name="eraser_pad", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PAD_HALF_M),
                     rgba=[0.85, 0.85, 0.8, 1.0], contype=2, conaffinity=1, group=1,
                     solref=[0.004, 1.0], friction=[0.3, 0.005, 0.0001], density=0.0)

    def place(self, env: Env, rng: np.random.Generator) -> BoardState:
        model = env.model
        tilt = rng.uniform(*TILT_RANGE_RAD) if env.variant == "ood-task" else 0.0
        yaw = rng.uniform(-0.2, 0.2)
        R = board_rotation(yaw, tilt)
        centre_xy = np.array([rng.uniform(0.48, 0.56), rng.uniform(-0.08, 0.08)])
        # the near edge rests on the table; sink the plate a few mm to vary the top's height
        top_z = rng.uniform(0.011, 0.016) / np.cos(tilt) + BOARD_HALF_M[0] * np.sin(tilt)
        W_p_board = np.r_[centre_xy, top_z]
        env.place_mocap("board", W_p_board, W_R=R)
        if env.variant == "ood-task":
            far = W_p_board + R @ np.array([BOARD_HALF_M[0] - 0.04, 0.0, -2 * BOARD_HALF_M[2]])
            env.place_mocap("wedge", far - [0.0, 0.0, 0.05], yaw)
        # the marked area: a little off the board's centre; every cell dirty again
        area_xy = rng.uniform(-0.02, 0.02, 2)
        model.geom_pos[self._dirt_ids(model), :2] = CELLS + area_xy
        return BoardState(pos=W_p_board, rot=R, yaw=yaw, tilt=tilt, area_xy=area_xy,
                          cleared=np.zeros(len(CELLS), dtype=bool))

    def tint(self, env: Env, state: BoardState, rng: np.random.Generator) -> None:
        model, dirt = env.model, self._dirt_ids(env.model)
        scene.jitter_rgba(model, [model.geom("board_plate").id], rng, amount=0.04)
        scene.jitter_rgba(model, list(dirt), rng, amount=0.08)
        scene.jitter_rgba(model, [model.geom("robot/eraser_pad").id], rng, amount=0.1)
        model.geom_rgba[dirt, 3] = 1.0

    @staticmethod
    def _dirt_ids(model) -> np.ndarray:
        start = model.geom("dirt0").id
        return np.arange(start, start + len(CELLS))

    # wiping physics and success --------------------------------------------------------------
    def contact_force(self, env: Env) -> float:
        """Normal force of the board on the pad [N] (MuJoCo contact ground truth)."""
        model = env.model
        return normal_force(model, env.data, model.geom("robot/eraser_pad").id,
                            model.geom("board_plate").id)

    def object_pose(self, env: Env) -> tuple[np.ndarray, np.ndarray]:
        """The centre of the marked area on the board's top face, in the board's orientation."""
        s = env.state
        return s.pos + s.rot @ np.r_[s.area_xy, 0.0], np.asarray(s.rot).copy()

    def on_force(self, env: Env, force: float) -> None:
        """The wiping physics, at every force sample: the cells under a pressing pad clear."""
        if force < CLEAR_N:
            return
        model, data = env.model, env.data
        pad = model.geom("robot/eraser_pad").id
        W_R_pad = data.geom_xmat[pad].reshape(3, 3)
        R, p = env.state.rot, env.state.pos
        cells = CELLS + env.state.area_xy
        W_cells = p + np.c_[cells, np.zeros(len(cells))] @ R.T  # (N, 3) on the top face
        local = (W_cells - data.geom_xpos[pad]) @ W_R_pad  # cell centres in the pad frame
        inside = (np.abs(local[:, 0]) < PAD_HALF_M[0]) & (np.abs(local[:, 1]) < PAD_HALF_M[1])
        # the pad's face runs along local z = +half; the gap to the board along the pad normal
        gap = local[:, 2] - PAD_HALF_M[2]
        wiped = inside & (gap < CLEAR_GAP_M) & ~env.state.cleared
        if wiped.any():
            env.state.cleared |= wiped
            model.geom_rgba[self._dirt_ids(model)[wiped], 3] = 0.0

    def success(self, env: Env) -> bool:
        return self.metrics(env)["coverage"] >= SUCCESS_COVERAGE

    def metrics(self, env: Env) -> dict[str, float]:
        return {"coverage": float(env.state.cleared.mean()),
                "board_tilt_deg": float(np.rad2deg(env.state.tilt))}

    def make_operator(self, env: Env, rng: np.random.Generator) -> WipeOperator:
        s = env.state
        return WipeOperator(s.pos, s.yaw, s.tilt, s.area_xy, env.follower.tcp_pos, rng)


class WipeOperator(ScriptedOperator):
    """Approach, lower until the pad is felt on the board, then wipe a boustrophedon over the
    marked area, the felt normal force regulated by the commanded depth. Perception: the board
    pose with mm and sub-degree errors (a few mm of height is the whole force range at 3 kN/m).
    Feel: the force fed back, low-passed, tared in free air, along the estimated board normal."""

    TOUCH_N = 2.0  # [N] felt normal force that means "the pad is on the board"
    TARGET_N = 11.0  # [N] pressure to keep while wiping (band ~8-15 N)
    DEPTH_GAIN = 0.0025  # [m/(N s)] integral gain of depth on the force error
    HOVER_M = 0.03  # [m] above the board before lowering
    LOWER_SPEED, WIPE_SPEED = 0.015, 0.06  # [m/s] lowering; along the path
    STEER_GAIN = 0.05  # [-] share of the seen in-plane error corrected each 10 ms
    LANE_X_M = (-0.045, 0.0, 0.045)  # [m] lanes across the marked area (board x)
    SWEEP_Y_M = AREA_HALF_M[1] - PAD_HALF_M[1] + 0.012  # [m] the pad centre runs to +- this

    def __init__(self, board_pos, board_yaw, board_tilt, area_xy, tcp_start,
                 rng: np.random.Generator, target_n: float | None = None):
        super().__init__(tcp_start, rng)
        self.p_board = np.asarray(board_pos) + clipped_normal(rng, [0.0015, 0.0015, 0.002], 0.004)
        self.yaw = float(board_yaw) + float(clipped_normal(rng, 0.01, 0.02))
        self.tilt = float(board_tilt) + float(clipped_normal(rng, 0.01, 0.02))
        self.R_board = board_rotation(self.yaw, self.tilt)
        self.normal = self.R_board[:, 2]
        self.R_tool = self.R_board @ GRIPPER_DOWN  # the pad's face parallel to the board
        self.area_xy = np.asarray(area_xy) + clipped_normal(rng, 0.0015, 0.004, 2)
        self.target_n = self.TARGET_N if target_n is None else target_n
        self.path = self._path()
        self.s = 0.0  # [m] arc length travelled along the path
        self.height = self.HOVER_M  # [m] the pad face's commanded height above the board estimate
        self.bias = np.zeros(3)  # [N] felt in free air (the pad's weight), tared
        self.fn = 0.0  # [N] felt normal force
        self.correction = np.zeros(2)  # [m] visual correction of the hand, board plane
        self.eye_bias = clipped_normal(rng, 0.001, 0.002, 2)  # [m] seeing the pad

    def _path(self) -> np.ndarray:
        """Boustrophedon waypoints of the pad centre in the board frame [m], shape (K, 2)."""
        points = []
        for i, x in enumerate(self.LANE_X_M):
            ys = (-self.SWEEP_Y_M, self.SWEEP_Y_M) if i % 2 == 0 else (self.SWEEP_Y_M, -self.SWEEP_Y_M)
            points += [(x, ys[0]), (x, ys[1])]
        return np.array(points) + self.area_xy

    def _along(self, s: float) -> tuple[np.ndarray, bool]:
        """The path point at arc length ``s`` and whether the path is finished."""
        for a, b in zip(self.path[:-1], self.path[1:], strict=True):
            length = float(np.linalg.norm(b - a))
            if s <= length:
                return a + (b - a) * (s / length), False
            s -= length
        return self.path[-1], True

    def _tcp(self, xy: np.ndarray, height: float) -> np.ndarray:
        """The tcp target that puts the pad's face (at rest) ``height`` above board point ``xy``."""
        on_board = self.p_board + self.R_board @ np.r_[xy, 0.0]
        return on_board + self.normal * (height + PAD_FACE_M)

    def act(self, view: OperatorView) -> OperatorCommand:
        t, dt = view.time_s, DT_S
        self.fn = float((self.feel(view) - self.bias) @ self.normal)
        first, _ = self._along(0.0)
        if self.phase == "approach":
            u = self.share(t, 2.0)
            R = self.R_tool if u >= 1.0 else slerp(GRIPPER_DOWN, self.R_tool, u)
            if t - self.t_phase > 2.4:  # settled in free air: tare what the hand feels
                self.bias = self.felt.copy()
                self.goto("lower", t)
            return self.command(self.from_start(self._tcp(first, self.HOVER_M), u), R, FINGER_M)
        xy = first
        if self.phase == "lower":
            self.height -= self.LOWER_SPEED * dt
            if self.fn > self.TOUCH_N:
                self.goto("press", t)
        elif self.phase in ("press", "wipe"):
            self.height -= self.DEPTH_GAIN * (self.target_n - self.fn) * dt
            self.height = float(np.clip(self.height, -0.03, self.HOVER_M))
            if self.phase == "press" and (t - self.t_phase > 1.0 or
                                          abs(self.fn - self.target_n) < 2.0):
                self.goto("wipe", t)
            if self.phase == "wipe":
                self.s += self.WIPE_SPEED * dt
                xy, finished = self._along(self.s)
                if finished:
                    self.goto("lift", t)
        if self.phase == "lift":
            xy, _ = self._along(self.s)
            self.height += 0.05 * dt
            if self.height > 0.02:
                self.phase = "done"
                return self.command(view.leader_tcp_pos, self.R_tool, FINGER_M, done=True)
        # watch the eraser and steer it onto the path: pressing and friction push it aside
        seen = self.R_board.T @ (view.follower_tcp_pos - self.p_board)
        self.correction += self.STEER_GAIN * (xy - (seen[:2] + self.eye_bias))
        self.correction = np.clip(self.correction, -0.04, 0.04)
        return self.command(self._tcp(xy + self.correction, self.height), self.R_tool, FINGER_M)


TASK = WipeWhiteboard(
    name="wipe_whiteboard", instruction="wipe the marked area of the whiteboard clean",
    variants=("nominal", "ood-task"), trials={"nominal": 12, "ood-task": 10}, payload=HOLDER,
    max_duration_s=24.0, finger_m=FINGER_M, start_x_m=(0.38, 0.45), start_z_m=0.25,
    force_every=CLEAR_EVERY,
    torque_reveals="how hard the eraser presses: skimming the board (dirt stays) and pressing "
                   "10 N (dirt wiped) look alike at 96x96, a few pixels of dirt left behind, but "
                   "differ by newtons in tau_ext")
