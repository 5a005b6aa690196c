"""Leader-follower teleoperation with force feedback, in simulation.

The leader is a homologous arm (the same kinematic model, Pinocchio dynamics, motors that cancel
its gravity). A scripted operator holds it like a person would: a joint-space spring toward the
configuration its intent maps to (IK of a tcp pose). The follower tracks the leader's joint state
under impedance control; the follower's external torque is replayed on the leader's joints
(force feedback), so the operator feels contact and reacts.

Each stream is recorded at its own rate with its own timestamps (the raw episode file, docs/ARCHITECTURE.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import pinocchio as pin

from stages.sim.clocks import FOLLOWER_RATE_HZ, LEADER_RATE_HZ, OPERATOR_RATE_HZ, every
from stages.sim.control import critical_damping
from stages.sim.env import Env
from stages.sim.kinematics import Kinematics, felt_force
from stages.sim.robot import NQ_ARM, pinocchio_model

OPERATOR_STIFFNESS = np.array([400.0, 400.0, 400.0, 400.0, 150.0, 100.0, 40.0])  # [N m/rad]


@dataclass
class OperatorView:
    """What the scripted operator perceives at one tick.

    leader_tcp_pos: W_p of the leader's tcp [m] (its own hand); felt_force: the force feedback
    at the leader's handle [N], world frame, (3,); follower_tcp_pos, follower_tcp_rot: W_p and
    W_R of the follower's tcp [m], what the person sees of the robot and what it holds
    (operators add their own perception error); time_s: since the episode start [s].
    """

    time_s: float
    leader_tcp_pos: np.ndarray
    felt_force: np.ndarray
    follower_tcp_pos: np.ndarray
    follower_tcp_rot: np.ndarray | None = None


@dataclass
class OperatorCommand:
    """The operator's intent: a tcp pose for the leader, a finger opening, and 'done'."""

    W_p_tcp: np.ndarray
    W_R_tcp: np.ndarray
    finger_m: float
    done: bool = False
    phase: str = ""


class Operator(Protocol):
    """A person at the leader arm (``stages.tasks.operator`` scripts one per task; a person at
    a keyboard is :class:`stages.sim.human.HumanOperator`)."""

    def act(self, view: OperatorView) -> OperatorCommand:
        """The intent at this operator tick (``OPERATOR_RATE_HZ``)."""


class Leader:
    """The leader arm: 9-dof Pinocchio model, semi-implicit Euler at ``dt_s``."""

    def __init__(self, dt_s: float):
        self.model = pinocchio_model(None)
        self.data = self.model.createData()
        self.dt_s = dt_s
        self.q = np.zeros(self.model.nq)
        self.qd = np.zeros(self.model.nv)
        self.qdd = np.zeros(self.model.nv)

    def reset(self, q_arm: np.ndarray, finger_m: float) -> None:
        self.q[:] = np.r_[q_arm, finger_m, finger_m]
        self.qd[:] = 0.0
        self.qdd[:] = 0.0

    def step(self, tau_hand: np.ndarray, tau_feedback: np.ndarray) -> None:
        """Advance under the operator's torque and the feedback torque (7,), gravity cancelled."""
        tau = pin.computeGeneralizedGravity(self.model, self.data, self.q)
        tau[:NQ_ARM] += tau_hand + tau_feedback
        tau -= np.asarray(self.model.damping) * self.qd
        self.qdd = pin.aba(self.model, self.data, self.q, self.qd, tau)
        self.qdd[NQ_ARM:] = 0.0  # the leader's gripper is a trigger, not simulated
        self.qd += self.qdd * self.dt_s
        self.q += self.qd * self.dt_s

    def inertia_diag(self) -> np.ndarray:
        return pin.crba(self.model, self.data, self.q).diagonal()[:NQ_ARM]


@dataclass
class Streams:
    """Multi-rate recordings of one episode: ``{stream: {field: list of samples}}``.

    follower (500 Hz), leader (250 Hz), command (the policy rate: the actions a_k), cameras
    (30 Hz)."""

    follower: dict[str, list] = field(default_factory=dict)
    leader: dict[str, list] = field(default_factory=dict)
    command: dict[str, list] = field(default_factory=dict)
    cameras: dict[str, dict[str, list]] = field(default_factory=dict)
    phases: list[tuple[float, str]] = field(default_factory=list)

    @staticmethod
    def add(stream: dict[str, list], **samples) -> None:
        """Append one sample of every field to ``stream`` (copies)."""
        for key, value in samples.items():
            stream.setdefault(key, []).append(np.array(value, copy=True))

    def arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """The streams as arrays, ``{"follower": {...}, "leader": {...}, "command": {...},
        "camera/<name>": ...}``."""
        out = {name: {k: np.stack(v) for k, v in stream.items()}
               for name, stream in (("follower", self.follower), ("leader", self.leader),
                                    ("command", self.command))}
        for name, stream in self.cameras.items():
            out[f"camera/{name}"] = {k: np.stack(v) for k, v in stream.items()}
        return out


OnTick = Callable[[Env, OperatorView, OperatorCommand], None]


def run_episode(env: Env, operator: Operator, record: bool = True,
                on_tick: OnTick | None = None,
                perturb: Callable[[], np.ndarray] | None = None) -> Streams:
    """Teleoperate one episode of ``env`` (already reset) until the operator is done or time is up.

    Every stream is sampled at the instant it is stamped with: at step i (time i·dt) the
    follower's state, the camera frame and the leader are read *before* the step is taken,
    and on policy ticks the leader's joints and the operator's finger command are sent to the
    follower as the command a_k (the action contract, :mod:`stages.sim.command`), recorded in the
    ``command`` stream.

    ``on_tick(env, view, command)``, when given, is called at every operator tick after the
    operator acted (the viewer draws the force and paces the loop to the wall clock there);
    it changes nothing of the episode.

    ``perturb()``, when given, is drawn at every policy tick and added to the arm's joint
    targets sent to the follower (DART-style recovery data): the follower is pushed off the
    operator's path and the operator corrects from where it lands, while the ``command``
    stream records the command the operator sent (the label), the noisy one as ``sent_q``.
    """
    dt = env.dt_s
    leader = Leader(dt)
    leader.reset(env.follower.q[:NQ_ARM], env.follower.q[NQ_ARM])
    leader_kin = Kinematics(leader.model)
    streams = Streams()
    q_intent = leader.q.copy()
    finger = float(env.follower.q[NQ_ARM])
    tau_fb = np.zeros(NQ_ARM)
    op_every = every(OPERATOR_RATE_HZ, dt)
    fol_every, lead_every = every(FOLLOWER_RATE_HZ, dt), every(LEADER_RATE_HZ, dt)
    n_ticks = round(env.task.max_duration_s / dt)
    phase = ""
    for tick in range(n_ticks):
        t = env.time_s
        if record and tick % fol_every == 0:
            obs = env.lowdim()
            Streams.add(streams.follower, t=t, q=obs["robot0_joint_pos"],
                         dq=obs["robot0_joint_vel"], tau=obs["robot0_joint_torque"],
                         tau_ext=obs["robot0_tau_ext"], gripper_qpos=obs["robot0_gripper_qpos"],
                         eef_pos=obs["robot0_eef_pos"],
                         object_pose=obs["privileged_object_pose"])
        if record and env.renderer is not None and env.camera_due():
            for name, frame in env.render_frame().items():
                Streams.add(streams.cameras.setdefault(name, {}), t=t, rgb=frame)
        if tick % op_every == 0:
            W_p, _ = leader_kin.tcp(leader.q)
            # what the hand feels, scaled back to the follower's contact force [N]
            gain = env.task.feedback_gain
            felt = (felt_force(leader_kin.jacobian(leader.q), tau_fb)[:3] / gain if gain > 0
                    else np.zeros(3))
            view = OperatorView(t, W_p, felt, env.follower.tcp_pos, env.follower.tcp_rot)
            command = operator.act(view)
            if command.done:
                break
            if on_tick is not None:
                on_tick(env, view, command)
            q_intent = leader_kin.solve(q_intent, command.W_p_tcp, command.W_R_tcp, iters=20)
            finger = command.finger_m
            if command.phase != phase:
                phase = command.phase
                streams.phases.append((t, phase))
        if tick % env.period_ticks == 0:  # a policy tick: the leader's joints are the command
            # float32, as the dataset stores it: a replay sends bit-identical commands
            action = np.r_[leader.q[:NQ_ARM], finger].astype(np.float32)
            sent = action
            if perturb is not None:  # the follower gets the noisy command, the label is clean
                sent = action.copy()
                sent[:NQ_ARM] += np.asarray(perturb(), dtype=np.float32)
            env.send(sent)
            if record:
                noisy = {} if perturb is None else {"sent_q": sent[:NQ_ARM]}
                Streams.add(streams.command, t=t, q=action[:NQ_ARM], gripper=finger, **noisy)
        if record and tick % lead_every == 0:
            Streams.add(streams.leader, t=t, q=leader.q[:NQ_ARM], gripper=finger,
                         tau_feedback=tau_fb)
        damping = critical_damping(OPERATOR_STIFFNESS, leader.inertia_diag(), 1.0)
        tau_hand = (OPERATOR_STIFFNESS * (q_intent[:NQ_ARM] - leader.q[:NQ_ARM])
                    - damping * leader.qd[:NQ_ARM])
        tau_fb = env.task.feedback_gain * env.follower.tau_ext
        leader.step(tau_hand, tau_fb)
        env.tick()
    return streams
