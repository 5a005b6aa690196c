"""USB insertion: a USB-A plug held in the gripper, a receptacle with sub-millimetre clearance.

The plug is a 12 x 4.5 mm metal shell (the rigid payload, modelled in Pinocchio and MuJoCo) in
front of a 16 x 8 mm plastic housing (a massless collision geom added by :meth:`add_tool`). The
receptacle is a block with a 12.6 x 5.1 mm slot, 14 mm deep (0.3 mm clearance a side across
the wide face, 0.3 mm across the narrow one), on a seeded random pose on the table; the OOD
variant ``ood-task`` raises it on a 45 mm pedestal and changes its colours.

Success: by forward kinematics of the follower, the shell's tip inside the slot and at least
11 mm (of 12) below the receptacle's face, i.e. the housing seated on the face.
What the torque reveals: the shell resting on the face 0.3-1 mm off the slot, sliding over
it, dropping in and seating on the face are all the same picture at 96x96, but tau_ext shows
the face's upward push, its vanishing on the drop, and the sharp rise when the housing seats.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from stages import visuals, world
from stages.contact import geom_contact_force
from stages.kinematics import GRIPPER_DOWN, rot_z
from stages.robot import HOME_Q, Payload
from stages.tasks.base import Operator, OperatorCommand, OperatorView, Task

SHELL_HALF_M = (0.006, 0.00225)  # [m] half width of the metal shell (x: wide face, y: narrow)
SHELL_LENGTH_M = 0.012  # [m] inserted length
HOUSING_HALF_M = (0.008, 0.004, 0.012)  # [m] plastic housing, centred on the tcp
SHELL_OFFSET_M = HOUSING_HALF_M[2] + SHELL_LENGTH_M / 2  # [m] shell centre along the tcp z axis
TIP_M = SHELL_OFFSET_M + SHELL_LENGTH_M / 2  # [m] shell tip along the tcp z axis
SLOT_HALF_M = (0.0063, 0.00255)  # [m] half size of the slot: 0.3 mm clearance a side
SLOT_DEPTH_M = 0.014  # [m]
BLOCK_HALF_M = (0.02, 0.014)  # [m] outer half size of the receptacle block
SOCKET_TOP_M = {"nominal": 0.03, "ood-task": 0.075}  # [m] height of the receptacle face
SUCCESS_DEPTH_M = 0.011  # [m] tip below the face: seated within 1 mm
FINGER_M = 0.0042  # [m] finger opening per side, on the housing
CONTACT_SOLREF = [0.002, 1.0]  # stiff contacts: penetration well under the 0.3 mm clearance
METAL_FRICTION = [0.15, 0.005, 0.0001]
PLUG = Payload("usb_plug", (*SHELL_HALF_M, SHELL_LENGTH_M / 2), SHELL_OFFSET_M, 0.012,
               rgba=(0.78, 0.78, 0.8, 1.0))
SOCKET_RGBA = {"nominal": [0.15, 0.15, 0.17, 1.0], "ood-task": [0.85, 0.85, 0.8, 1.0]}


def _block_boxes(top_m: float) -> list[tuple[list[float], list[float]]]:
    """(centre, half size) of the receptacle's boxes in its frame: a base and four walls."""
    a, b = SLOT_HALF_M
    A, B = BLOCK_HALF_M
    floor = top_m - SLOT_DEPTH_M
    h = SLOT_DEPTH_M / 2
    zc = floor + h
    return [
        ([0.0, 0.0, floor / 2], [A, B, floor / 2]),  # base up to the slot's floor
        ([0.0, (b + B) / 2, zc], [A, (B - b) / 2, h]),  # long walls (beside the wide face)
        ([0.0, -(b + B) / 2, zc], [A, (B - b) / 2, h]),
        ([(a + A) / 2, 0.0, zc], [(A - a) / 2, b, h]),  # short walls
        ([-(a + A) / 2, 0.0, zc], [(A - a) / 2, b, h]),
    ]


@dataclass
class UsbInsertion(Task):
    name: str = "usb_insertion"
    instruction: str = "insert the usb plug into the socket"
    variants: tuple[str, ...] = ("nominal", "ood-task")
    trials: dict[str, int] = field(default_factory=lambda: {"nominal": 20, "ood-task": 10})
    payload: Payload | None = PLUG
    max_duration_s: float = 16.0
    torque_reveals: str = ("the plug resting on the socket face a fraction of a millimetre off "
                           "the slot, dropping in, and the housing seating on the face look the "
                           "same at 96x96; tau_ext shows the face's push, its loss and the "
                           "sharp rise at seating")

    def add_objects(self, spec, variant: str) -> None:
        import mujoco

        body = spec.worldbody.add_body(name="socket", mocap=True)
        for i, (pos, size) in enumerate(_block_boxes(SOCKET_TOP_M[variant])):
            body.add_geom(name=f"socket_box{i}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=pos,
                          size=size, rgba=SOCKET_RGBA[variant], contype=world.WORLD_CONTYPE,
                          conaffinity=world.WORLD_CONTYPE, solref=CONTACT_SOLREF,
                          friction=METAL_FRICTION)
        # the slot's dark mouth (visual only), and in the OOD scene a coloured mount plate
        body.add_geom(name="socket_mouth", type=mujoco.mjtGeom.mjGEOM_BOX,
                      pos=[0.0, 0.0, SOCKET_TOP_M[variant] - SLOT_DEPTH_M + 0.0005],
                      size=[*SLOT_HALF_M, 0.0005], rgba=[0.02, 0.02, 0.02, 1.0],
                      contype=0, conaffinity=0)
        if variant == "ood-task":
            body.add_geom(name="socket_plate", type=mujoco.mjtGeom.mjGEOM_BOX,
                          pos=[0.0, 0.0, 0.001], size=[0.035, 0.03, 0.001],
                          rgba=[0.7, 0.15, 0.12, 1.0], contype=0, conaffinity=0)

    def add_tool(self, robot_spec, variant: str) -> None:
        import mujoco

        plug = robot_spec.body(PLUG.name)
        shell = robot_spec.geom(PLUG.name)
        shell.solref, shell.friction = CONTACT_SOLREF, METAL_FRICTION
        # the housing: massless here (the payload body's inertia is explicit), so Pinocchio's
        # payload and MuJoCo's agree
        plug.add_geom(name="usb_housing", type=mujoco.mjtGeom.mjGEOM_BOX,
                      pos=[0.0, 0.0, -SHELL_OFFSET_M], size=list(HOUSING_HALF_M),
                      rgba=[0.1, 0.1, 0.12, 1.0] if variant == "nominal" else [0.2, 0.3, 0.75, 1.0],
                      contype=2, conaffinity=1, group=1, density=0.0, solref=CONTACT_SOLREF,
                      friction=[0.3, 0.005, 0.0001])

    def reset(self, env, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        pos = np.array([rng.uniform(0.45, 0.58), rng.uniform(-0.12, 0.12), 0.0])
        yaw = rng.uniform(-0.3, 0.3)
        env.place_mocap("socket", pos, yaw)
        env.state.update(socket_pos=pos, socket_yaw=yaw, socket_top=SOCKET_TOP_M[env.variant])
        visuals.jitter_lights(env.model, rng)
        visuals.jitter_material(env.model, "table", rng)
        visuals.jitter_rgba(env.model, [env.model.geom(f"socket_box{i}").id for i in range(5)],
                            rng, amount=0.08)
        start = np.array([rng.uniform(0.38, 0.46), rng.uniform(-0.05, 0.05), 0.22])
        q = env.kinematics.solve(np.r_[HOME_Q, 0.01, 0.01], start, GRIPPER_DOWN, iters=200)
        return q[:7], FINGER_M

    # success -------------------------------------------------------------------------------
    def _tip_in_socket(self, env) -> np.ndarray:
        """The shell's tip centre in the socket frame [m] (forward kinematics of the follower)."""
        tip = env.follower.tcp_pos + env.follower.tcp_rot[:, 2] * TIP_M
        return rot_z(-env.state["socket_yaw"]) @ (tip - env.state["socket_pos"])

    def success(self, env) -> bool:
        x, y, z = self._tip_in_socket(env)
        inside = abs(x) < SLOT_HALF_M[0] and abs(y) < SLOT_HALF_M[1]
        return bool(inside and z <= env.state["socket_top"] - SUCCESS_DEPTH_M)

    def metrics(self, env) -> dict[str, float]:
        x, y, z = self._tip_in_socket(env)
        # depth below the socket's top, and how far off the slot's centre line the tip is
        return {"depth_m": float(env.state["socket_top"] - z), "off_axis_m": float(np.hypot(x, y))}

    def object_pose(self, env) -> tuple[np.ndarray, np.ndarray]:
        body = env.model.body("socket").id
        return env.data.xpos[body].copy(), env.data.xmat[body].reshape(3, 3).copy()

    def on_tick(self, env) -> None:
        if round(env.time_s / env.dt_s) % 10 == 0:
            model, data = env.model, env.data
            force = sum(geom_contact_force(model, data, model.geom(name).id)
                        for name in ("robot/usb_plug", "robot/usb_housing"))
            env.peak_force_n = max(env.peak_force_n, float(np.linalg.norm(force)))

    def make_operator(self, env, rng: np.random.Generator) -> Operator:
        return UsbOperator(env.state["socket_pos"], env.state["socket_yaw"],
                           env.state["socket_top"], env.follower.tcp_pos, rng)


class UsbOperator(Operator):
    """Approach, touch the face, spiral search under light pressure, push in until it seats.

    Perception: the socket's pose with ~0.6 mm of visual error (a close look), the plug's
    position with a 0.2 mm bias. Feel: the force fed back to the leader, low-passed.
    Decisions by feel: touching the face, the drop into the slot, seating, and a jam (a hard
    push with the tip still shallow: back off and go again).
    """

    TOUCH_N = 2.5  # [N] upward feel that means "resting on the face"
    SEAT_N = 3.0  # [N] upward feel, tip deep enough: the housing sits on the face
    JAM_N = 8.0  # [N] upward feel with the tip shallow: jammed
    PRESS_M = 0.003  # [m] how far below the touched face the hand pushes while searching
    SEARCH_SPEED = 0.006  # [m/s] along the spiral
    SPIRAL_PITCH_M = 0.0004  # [m] radial step per turn
    SEARCH_RADIUS_M = 0.0024  # [m] look again past this
    DROP_M = 0.002  # [m] the tip below the face by this much: it dropped into the slot
    LOST_N = 0.5  # [N] upward feel while searching below which the face no longer holds it
    RETRIES = 2  # jams at one spot before the search goes on

    def __init__(self, socket_pos, socket_yaw, socket_top, tcp_start, rng: np.random.Generator):
        self.rng = rng
        self.socket_pos, self.socket_yaw = np.asarray(socket_pos), float(socket_yaw)
        self.top = float(socket_top)
        self._look()
        self.R_goal = rot_z(self.yaw_est) @ GRIPPER_DOWN
        self.start = np.asarray(tcp_start, dtype=float)
        self.phase, self.t_phase = "approach", 0.0
        self.z_target = 0.0
        self.theta, self.jams, self.tries = 0.0, 0, 0
        self.fz = 0.0  # [N] felt upward force, low-passed
        self.surface_z = self.top  # [m] where the tip last touched the face
        self.correction = np.zeros(2)  # [m] visual correction of the hand's xy
        self.eye_bias = np.clip(rng.normal(0.0, 0.0002, 2), -0.0005, 0.0005)  # [m] of the plug
        self.xy = self.est[:2].copy()

    def _look(self) -> None:
        """Estimate the socket's pose by eye: sub-millimetre to millimetre error."""
        err = np.clip(self.rng.normal(0.0, 0.0006, 2), -0.0015, 0.0015)
        self.est = self.socket_pos + np.r_[err, 0.0]
        self.yaw_est = self.socket_yaw + float(np.clip(self.rng.normal(0.0, 0.003), -0.008, 0.008))

    def _goto(self, phase: str, t: float) -> None:
        self.phase, self.t_phase = phase, t

    def _command(self, phase: str | None = None, done: bool = False) -> OperatorCommand:
        tcp = np.r_[self.xy, self.z_target + TIP_M]  # the plug points down: tcp is TIP_M above
        return OperatorCommand(tcp, self.R_goal, FINGER_M, done=done, phase=phase or self.phase)

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        self.fz = 0.8 * self.fz + 0.2 * float(view.felt_force[2])  # what a hand feels: ~50 ms lag
        fz = self.fz
        tip_z = view.leader_tcp_pos[2] - TIP_M
        top = self.top
        if self.phase == "approach":
            s = min(1.0, (t - self.t_phase) / 2.0)
            s = s * s * s * (10 - 15 * s + 6 * s * s)  # minimum jerk
            goal = np.r_[self.est[:2], top + 0.010 + TIP_M]
            pos = (1 - s) * self.start + s * goal
            R = rot_z(s * self.yaw_est) @ GRIPPER_DOWN
            if s >= 1.0:
                self._goto("descend", t)
                self.z_target = top + 0.010
            return OperatorCommand(pos, R, FINGER_M, phase="approach")
        if self.phase == "descend":
            self.z_target -= (0.02 if self.z_target > top + 0.003 else 0.006) / 100.0
            if tip_z < self.surface_z - self.DROP_M:
                self._goto("insert", t)  # no resistance at the face: it went straight in
            elif fz > self.TOUCH_N or (self.z_target < tip_z - 0.003 and tip_z < top + 0.003):
                self.surface_z = tip_z  # resting on the face: search under light pressure
                self.z_target = tip_z - self.PRESS_M
                self._goto("search", t)
        elif self.phase == "search":
            self._search(view, t)
        elif self.phase == "insert":
            speed = 0.015 if tip_z > top - SHELL_LENGTH_M + 0.003 else 0.004  # [m/s] slow to seat
            self.z_target = max(self.z_target - speed / 100.0, top - SLOT_DEPTH_M - 0.002)
            if fz > self.SEAT_N and tip_z <= top - SUCCESS_DEPTH_M - 0.0003:
                self._goto("seated", t)  # the housing pushes back from the face: home
            elif fz > self.JAM_N and tip_z > top - SUCCESS_DEPTH_M:
                self.jams += 1  # pushing hard and still shallow: jammed, back off and retry
                self.tries += 1
                self.z_target = tip_z + 0.002
                self._goto("backoff", t)
        elif self.phase == "backoff":
            if t - self.t_phase > 0.3 and self.tries >= self.RETRIES:
                self.tries = 0  # not over the slot after all: search on from here
                self.z_target = self.surface_z - self.PRESS_M
                self._goto("search", t)
            elif t - self.t_phase > 0.3:
                self._goto("insert", t)
        elif self.phase == "seated":
            # ease off to a light hold: the housing stays on the face
            self.z_target = min(self.z_target + 0.005 / 100.0, top - SHELL_LENGTH_M - 0.001)
            if t - self.t_phase > 0.4:
                return self._command("done", done=True)
        return self._command()

    def _search(self, view: OperatorView, t: float) -> None:
        self.theta += self.SEARCH_SPEED / 100.0 / max(self._radius(), 0.0004)
        r = self._radius()
        path = self.est[:2] + r * np.array([np.cos(self.theta), np.sin(self.theta)])
        # watch the plug and steer it onto the spiral: friction on the face drags it sideways
        seen = view.follower_tcp_pos[:2] + self.eye_bias
        self.correction += 0.01 * (path - seen)
        self.xy = path + self.correction
        tip_z = view.leader_tcp_pos[2] - TIP_M
        if tip_z < self.surface_z - self.DROP_M or self.fz < self.LOST_N:
            # the face's push gave way: the shell is over the slot; stop there and push in
            self.xy = view.leader_tcp_pos[:2].copy()
            self._goto("insert", t)
        elif r > self.SEARCH_RADIUS_M:
            self._look()
            self.theta = 0.0
            self.z_target = self.top + 0.003
            self.correction[:] = 0.0
            self.xy = self.est[:2].copy()
            self._goto("descend", t)

    def _radius(self) -> float:
        return self.SPIRAL_PITCH_M * self.theta / (2 * np.pi)


TASK = UsbInsertion()
