"""Rolling plasticine: a plastic blob rolled into a long cylinder under a flat palm.

The blob is a flex body (tetrahedra, viscoplastic: ``<elasticity yield=...>``), a Ø20x30 mm
cylinder (L/D 1.53) at a seeded pose; the robot holds a flat palm (a rigid payload). The
operator's hand is stiff (``feedback_gain`` 0.25: the palm goes where it is told, the full force
is felt): it lowers the palm onto the blob, rolls it back and forth across the log's axis while
closing the palm-to-table gap stroke by stroke (by eye: each stroke presses PRESS_INTO_M below
the log's thickness as last seen, so the palm's height follows what the cameras show, not a
count of strokes), eases off whenever the felt force (felt
a hand's lag ahead) passes a cap and keeps a lighter gap after a stroke felt too hard, stops
once the log looks long enough, rounds it with two strokes at a light felt touch, and lifts.
Success (after the lift, from the flex vertices): the palm clear of the log, L/D >= 2.7,
ovality <= 1.2, volume ratio >= 0.97, no inverted tetrahedra, worst tet quality >= 0.1, peak
palm force <= 15 N; over-pressing thins the log until elements invert, pressing without rolling
flattens it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from stages.sim import scene
from stages.sim.clocks import OPERATOR_RATE_HZ
from stages.sim.env import Env
from stages.sim.flex import cylinder_mesh, cylinder_shape, flexcomp_xml
from stages.sim.kinematics import GRIPPER_DOWN, rot_z
from stages.sim.robot import Payload
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.base import EpisodeState, Task
from stages.tasks.operator import ScriptedOperator, clipped_normal, per_tick

BLOB_RADIUS_M, BLOB_LENGTH_M = 0.010, 0.030  # [m] of the meshed cylinder
VERTEX_RADIUS_M = 0.0005  # [m] collision radius of the flex vertices
BLOB_MASS_KG = 0.014
BLOB_HOME = np.array([0.5, 0.0, BLOB_RADIUS_M + VERTEX_RADIUS_M])  # [m] compiled pose (axis along y)
TIMESTEP_S = 0.002  # [s] plasticity needs the discrete integrator; 2 ms halves the cost
# 5 sections along the axis (95 vertices, 288 tets; 7 cost more and rolled no better); with the
# Newton solver a step takes 1.5 iterations on average (benchmarks/plasticine_physics.py)
MESH_LAYERS = 5
CONTACT = {"condim": 3, "friction": [1.0, 0.005, 0.0001], "solref": [0.001, 1.0],
           "solimp": [0.99, 0.9999, 0.0002, 0.5, 2.0]}
PALM_HALF_M = (0.03, 0.04, 0.004)  # [m] palm box half extents in the tcp frame
PALM = Payload("palm", PALM_HALF_M, 0.012, 0.1, rgba=(0.6, 0.62, 0.66, 1.0))
PALM_BOTTOM_M = PALM.offset_m + PALM_HALF_M[2]  # [m] palm's underside along the tcp z axis
CLAY_CONTYPE = 4  # the clay touches only the table and the palm (not the arm's meshes: 3x cheaper)
COLOURS = {"nominal": (0.85, 0.42, 0.25), "ood-object": (0.25, 0.45, 0.9)}  # clay rgb

# success: the operator stops at a seen length of 44 mm and ends at L/D 2.78-3.12, ovality
# 1.04-1.16, quality 0.21-0.26, palm peaks 11.9-15.0 N (seeds 2000-2019 of the collection stream,
# 19/20, with the gap scheduled by strokes); rolling on inverts elements within a stroke or two
# (3.0 / 1.15 were tried first, for plates driven without an arm). The gap by the thickness seen
# (PRESS_INTO_M 0.45 mm, chosen over 0.35 mm's 19/20 on seeds 2000-2019: 20/20) succeeds 49/50
# on seeds 3000-3049, which nothing was tuned on
MIN_LD, MAX_OVALITY, MIN_VOLUME_RATIO, MIN_TET_QUALITY = 2.7, 1.2, 0.97, 0.1
MAX_PALM_FORCE_N = 15.0
LIFTED_M = 0.005  # [m] palm underside at least this far above the log's top
MESH_VERTS, MESH_TETS = cylinder_mesh(BLOB_RADIUS_M, BLOB_LENGTH_M, MESH_LAYERS)
ELASTICITY = 'young="3e6" poisson="0.3" damping="0.03" yield="0.00333"'


def log_shape(x: np.ndarray) -> dict[str, float]:
    """Shape of the deformed blob from its vertices x (N, 3) [m]."""
    return cylinder_shape(x, MESH_VERTS, MESH_TETS)


def _set_contact(geom) -> None:
    geom.condim, geom.priority = CONTACT["condim"], 1
    geom.friction, geom.solref, geom.solimp = CONTACT["friction"], CONTACT["solref"], CONTACT["solimp"]


class RollPlasticine(Task[EpisodeState]):
    def add_objects(self, spec, variant: str) -> None:
        spec.option.timestep = TIMESTEP_S
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_DISCRETE
        spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
        spec.option.iterations = 100
        table = spec.geom("table")
        _set_contact(table)
        table.contype = table.conaffinity = scene.WORLD_CONTYPE | CLAY_CONTYPE
        clay = mujoco.MjSpec.from_string(flexcomp_xml(
            "clay", MESH_VERTS + BLOB_HOME, MESH_TETS, COLOURS[variant], VERTEX_RADIUS_M,
            BLOB_MASS_KG, CONTACT, CLAY_CONTYPE, ELASTICITY))
        spec.attach(clay, frame=spec.worldbody.add_frame(), prefix="clay/")

    def add_tool(self, robot_spec, variant: str) -> None:
        palm = robot_spec.geom(PALM.name)
        _set_contact(palm)
        palm.conaffinity |= CLAY_CONTYPE

    def place(self, env: Env, rng: np.random.Generator) -> EpisodeState:
        model = env.model
        pos = np.array([rng.uniform(0.46, 0.54), rng.uniform(-0.06, 0.06), BLOB_HOME[2]])
        yaw = float(rng.uniform(-0.3, 0.3))
        bodies = model.flex_vertbodyid[model.flex_vertadr[0]: model.flex_vertadr[0] + model.flex_vertnum[0]]
        target = (rot_z(yaw) @ MESH_VERTS.T).T + pos
        for body, p in zip(bodies, target, strict=True):
            adr = model.jnt_qposadr[model.body_jntadr[body]]
            env.data.qpos[adr: adr + 3] = p - model.body_pos[body]
        return EpisodeState(pos=pos, yaw=yaw)

    def tint(self, env: Env, state: EpisodeState, rng: np.random.Generator) -> None:
        base = np.array(COLOURS[env.variant])
        env.model.flex_rgba[0, :3] = np.clip(base + rng.uniform(-0.08, 0.08, 3), 0.0, 1.0)

    def start_tcp(self, env: Env, state: EpisodeState, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
        start = state.pos + np.array([rng.uniform(-0.04, 0.0), rng.uniform(-0.03, 0.03), 0.0])
        start[2] = self.start_z_m
        return start, rot_z(state.yaw) @ GRIPPER_DOWN

    # success -------------------------------------------------------------------------------
    def metrics(self, env: Env) -> dict[str, float]:
        shape = log_shape(env.data.flexvert_xpos.copy())
        palm_bottom_z = float(env.follower.tcp_pos[2] - PALM_BOTTOM_M)
        shape["palm_clearance_m"] = palm_bottom_z - shape["top_z_m"]
        return shape

    def success(self, env: Env) -> bool:
        m = self.metrics(env)
        return bool(m["palm_clearance_m"] > LIFTED_M and m["l_over_d"] >= MIN_LD
                    and m["ovality"] <= MAX_OVALITY and m["volume_ratio"] >= MIN_VOLUME_RATIO
                    and m["inverted_tets"] == 0 and m["min_tet_quality"] >= MIN_TET_QUALITY
                    and env.peak_force_n <= MAX_PALM_FORCE_N)

    def object_pose(self, env: Env) -> tuple[np.ndarray, np.ndarray]:
        """The clay's centroid, turned by the log's starting yaw."""
        return env.data.flexvert_xpos.mean(axis=0), rot_z(env.state.yaw)

    def make_operator(self, env: Env, rng: np.random.Generator) -> RollOperator:
        data = env.data
        return RollOperator(env.state.pos, env.state.yaw, env.follower.tcp_pos, rng,
                            look=lambda: data.flexvert_xpos.copy())


class RollOperator(ScriptedOperator):
    """Approach, lower onto the blob, roll with a closing gap under a felt-force cap, stop when
    the log looks long enough, round it at a light touch, lift. Perception: the blob's pose, the
    log's axis and length and the palm's height by eye, with seeded errors. Feel: the upward
    force on the palm; the hand is stiff, so the palm's height is the control and the felt force
    the flow / safety signal (above CAP_N the log is being crushed, not rolled: ease off; a
    stroke that peaked above HARD_N: keep a lighter gap from then on)."""

    CAP_N = 7.0  # [N] ease off above this (contact peaks run ~1.7x the felt, low-passed force)
    STROKE_M = 0.025  # [m] half amplitude of a stroke
    STROKE_S = 2.0  # [s] one stroke (one way)
    START_GAP_M, END_GAP_M = 0.0205, 0.0160  # [m] palm-to-table gap at the first, last stroke
    STROKES, MAX_STROKES = 13, 15  # the gap schedule's; give up (round, lift) after MAX_STROKES
    SCHEDULE = "diameter"  # the gap's schedule: by the log's thickness seen | by strokes done
    PRESS_INTO_M = 0.00045  # [m] (diameter schedule) the gap below the thickness last seen
    TARGET_LEN_M = 0.044  # [m] the log seen this long at a stroke's end: stop (L/D ~ 2.65)
    LEAD_S = 0.05  # [s] the cap is felt ahead by the force's rise over this long (the hand's lag)
    HARD_N = 11.0  # [N] a stroke felt this hard (a spike past the cap) ...
    BACK_OFF_M = 0.0003  # [m] ... raises the gap schedule this much for the strokes after it
    ROUND_STROKES = 2  # strokes at a light touch once the log is long enough: round it, then lift
    ROUND_N = 2.0  # [N] the felt force held while rounding (below the flow of the rolling strokes)
    ROUND_GAIN = 0.001  # [m/s per N] palm speed per newton of felt force off ROUND_N
    GAP_GAIN = 0.05  # [-] per tick, visual correction of the hand's height
    PRESS_M_S, EASE_M_S = 0.002, 0.004  # [m/s] the fastest press down; the ease-off above the cap

    def __init__(self, blob_pos, blob_yaw, tcp_start, rng: np.random.Generator, look=None):
        super().__init__(tcp_start, rng)
        self.look = look  # () -> flex vertices (N, 3): what the eye sees of the clay
        self.centre = np.asarray(blob_pos, float) + np.r_[clipped_normal(rng, 0.001, 0.002, 2), 0]
        self.yaw_err = float(clipped_normal(rng, 0.02, 0.05))
        self.len_err_m = float(clipped_normal(rng, 0.0005, 0.001))
        self.yaw = float(blob_yaw) + self.yaw_err
        self.eye_bias_m = float(clipped_normal(rng, 0.0002, 0.0005))  # palm height
        self.z_tcp = 0.0  # [m] the hand's height
        self.eased = 0  # ticks spent easing off
        self.t_roll = 0.0
        self.peak_fz = 0.0
        self.fz_rate = 0.0  # [N/s] the felt force's rise, low-passed like the force
        self.stroke_fz = 0.0  # [N] the hardest felt force of the current stroke
        self.gap_offset_m = 0.0  # [m] added to the gap schedule after strokes felt too hard
        self.strokes_seen = 0
        self.length_seen_m = BLOB_LENGTH_M
        self.diameter_seen_m = 2 * BLOB_RADIUS_M

    @property
    def fz_ahead(self) -> float:
        """[N] the felt force a hand's lag ahead: the low-passed force plus its rise."""
        return self.fz + self.LEAD_S * max(self.fz_rate, 0.0)

    @property
    def R(self) -> np.ndarray:
        return rot_z(self.yaw) @ GRIPPER_DOWN

    @property
    def across(self) -> np.ndarray:  # the rolling direction, across the log's axis
        return rot_z(self.yaw)[:2, 0]

    def _hand(self, offset_m: float, z: float) -> np.ndarray:
        return np.r_[self.centre[:2] + offset_m * self.across, z]

    def _look_at_log(self) -> None:
        """At a stroke's end: the log's axis (the strokes stay across it), its length and its
        thickness."""
        if self.look is None:
            return
        clay = np.asarray(self.look())
        x = clay[:, :2]
        axis = np.linalg.svd(x - x.mean(0), full_matrices=False)[2][0]
        yaw = float(np.arctan2(-axis[0], axis[1]))  # the log lies along the palm's y axis
        yaw = (yaw - self.yaw + np.pi / 2) % np.pi - np.pi / 2 + self.yaw  # nearest to the last
        self.yaw += 0.5 * (yaw + self.yaw_err - self.yaw)
        self.length_seen_m = float(np.ptp((x - x.mean(0)) @ axis)) + self.len_err_m
        self.diameter_seen_m = float(np.ptp(clay[:, 2]))  # the log's thickness, as seen

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        before = self.fz
        self.feel(view)
        self.fz_rate = 0.8 * self.fz_rate + 0.2 * (self.fz - before) * OPERATOR_RATE_HZ
        gap_seen = view.follower_tcp_pos[2] - PALM_BOTTOM_M + self.eye_bias_m
        if self.phase == "approach":
            s = self.share(t, 1.5)
            goal = self._hand(-self.STROKE_M, 0.030 + PALM_BOTTOM_M)
            if s >= 1.0:
                self.z_tcp = goal[2]
                self.goto("descend", t)
            return self.command(self.from_start(goal, s), self.R, 0.0)
        if self.phase == "descend":  # lower beside the blob's top until the palm is at the start gap
            self.z_tcp -= per_tick(0.01)
            if gap_seen <= self.START_GAP_M + 0.002:
                self.goto("roll", t)
                self.t_roll = t
            return self.command(self._hand(-self.STROKE_M, self.z_tcp), self.R, 0.0)
        if self.phase == "roll":
            tau = (t - self.t_roll) / self.STROKE_S  # strokes done
            if int(tau) > self.strokes_seen:  # a stroke's end: look at the log
                self.strokes_seen = int(tau)
                if self.stroke_fz > self.HARD_N:  # that stroke pressed too hard: go lighter
                    self.gap_offset_m += self.BACK_OFF_M
                self.stroke_fz = 0.0
                self._look_at_log()
                if self.length_seen_m >= self.TARGET_LEN_M or self.strokes_seen >= self.MAX_STROKES:
                    self.goto("round", t)
            if self.SCHEDULE == "diameter":  # a press into the log as thick as it is seen
                gap_goal = (float(np.clip(self.diameter_seen_m - self.PRESS_INTO_M,
                                          self.END_GAP_M, self.START_GAP_M))
                            + self.gap_offset_m)
            else:  # the strokes done: a clock the images do not show
                k = min(1.0, tau / self.STROKES)
                gap_goal = (self.START_GAP_M + k * (self.END_GAP_M - self.START_GAP_M)
                            + self.gap_offset_m)
            if self.fz_ahead > self.CAP_N:  # crushing, not rolling: ease off at once
                self.z_tcp += per_tick(self.EASE_M_S)
                self.eased += 1
            else:  # follow the gap schedule by eye, never faster than a slow press
                step = self.GAP_GAIN * (gap_goal - gap_seen)
                self.z_tcp += float(np.clip(step, -per_tick(self.PRESS_M_S), per_tick(self.EASE_M_S)))
            self.peak_fz = max(self.peak_fz, self.fz)
            self.stroke_fz = max(self.stroke_fz, self.fz)
            offset = -self.STROKE_M * np.cos(np.pi * tau)  # one stroke: -A -> +A, the next back
            return self.command(self._hand(offset, self.z_tcp), self.R, 0.0)
        if self.phase == "round":  # strokes at a light felt touch: round the log, no dwell
            tau = (t - self.t_roll) / self.STROKE_S
            if tau >= self.strokes_seen + self.ROUND_STROKES:
                self.strokes_seen += self.ROUND_STROKES
                self.goto("lift", t)
            speed = self.ROUND_GAIN * (self.fz_ahead - self.ROUND_N)  # > 0: up, off the log
            self.z_tcp += float(np.clip(per_tick(speed), -per_tick(self.PRESS_M_S),
                                        per_tick(self.EASE_M_S)))
            offset = -self.STROKE_M * np.cos(np.pi * tau)
            return self.command(self._hand(offset, self.z_tcp), self.R, 0.0)
        if self.phase == "lift":
            self.z_tcp += per_tick(0.03)
            if t - self.t_phase > 1.0:
                self.phase = "done"
                return self.command(view.leader_tcp_pos, self.R, 0.0, done=True)
        end = -self.STROKE_M * np.cos(np.pi * self.strokes_seen)
        return self.command(self._hand(end, self.z_tcp), self.R, 0.0)


TASK = RollPlasticine(
    name="roll_plasticine", instruction="roll the plasticine into a long cylinder",
    variants=("nominal", "ood-object"), trials={"nominal": 12, "ood-object": 20}, payload=PALM,
    max_duration_s=40.0, timestep_s=TIMESTEP_S, start_z_m=0.09, force_every=5,
    force_geoms=("robot/palm",), force_cap_n=MAX_PALM_FORCE_N,
    feedback_gain=0.25,  # a stiff hand: the commanded palm height is what the palm does
    torque_reveals="whether the palm rolls the log (a few newtons, the flow threshold) or "
                   "crushes it (force rising past the cap): a millimetre of palm height, "
                   "invisible at 96x96, plain in tau_ext")
