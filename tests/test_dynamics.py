"""The compiled step against the laws it implements, step by step.

The follower's 1 kHz step shares one Pinocchio pass between controller and observer and runs
their arithmetic in compiled kernels; here the same trajectory is recomputed with plain
Pinocchio calls and numpy: the controller from ``rnea`` and ``crba`` (to rounding), the
observer in its own formulation (``C^T qd - g = M' qd - n``, to rounding) and in the textbook
one with Pinocchio's Coriolis matrix (to a few hundredths of a newton-metre).
"""

import numpy as np
import pinocchio as pin

from stages.sim import robot, scene
from stages.sim.control import STIFFNESS, critical_damping, impedance_torque
from stages.sim.dynamics import RigidBodyTerms
from stages.sim.follower import Follower
from stages.tasks import get_task


def _reference_run(follower: Follower, steps: int):
    """Drive the follower along a sine; recompute each step's torque and tau_ext by hand."""
    model, data = follower.pin_model, follower.pin_model.createData()
    limits = robot.effort_limits()
    viscous, gain, dt = np.asarray(model.damping), follower.observer.gain, follower.observer.dt_s
    r, integral, p0, mass_prev = np.zeros(9), np.zeros(9), None, None
    r_c, integral_c = np.zeros(9), np.zeros(9)  # the textbook observer, C^T qd from C
    worst_tau = worst_ext = worst_textbook = 0.0
    for k in range(steps):
        t = k * dt
        q_des = robot.HOME_Q + 0.2 * np.sin(3.0 * t)
        qd_des = 0.6 * np.cos(3.0 * t) * np.ones(7)
        qdd_des = -1.8 * np.sin(3.0 * t) * np.ones(7)
        q, qd = follower.q.copy(), follower.qd.copy()
        rnea = pin.rnea(model, data, q, qd, np.r_[qdd_des, 0.0, 0.0])[:7]
        inertia = pin.crba(model, data, q).diagonal()[:7]
        expect = np.clip(impedance_torque(rnea, q[:7], qd[:7], q_des, qd_des, STIFFNESS,
                                          critical_damping(STIFFNESS, inertia, 1.0)),
                         -limits, limits)
        follower.step(q_des, qd_des, qdd_des, 0.02)
        worst_tau = max(worst_tau, np.abs(follower.tau - expect).max())
        q, qd, tau = follower.q, follower.qd, follower.data.qfrc_actuator[follower.dof_idx]
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        momentum = mass @ qd
        mass_prev = mass if mass_prev is None else mass_prev
        beta = (mass - mass_prev) @ qd / dt - pin.nonLinearEffects(model, data, q, qd) - viscous * qd
        mass_prev = mass
        p0 = momentum if p0 is None else p0
        integral += (tau + beta + r) * dt
        r = gain * (momentum - p0 - integral)
        worst_ext = max(worst_ext, np.abs(follower.tau_ext - r[:7]).max())
        beta_c = (pin.computeCoriolisMatrix(model, data, q, qd).T @ qd
                  - pin.computeGeneralizedGravity(model, data, q) - viscous * qd)
        integral_c += (tau + beta_c + r_c) * dt
        r_c = gain * (momentum - p0 - integral_c)
        worst_textbook = max(worst_textbook, np.abs(follower.tau_ext - r_c[:7]).max())
    assert worst_textbook < 0.02, worst_textbook
    return worst_tau, worst_ext


def test_step_equals_the_textbook_controller_and_observer():
    follower = Follower(scene.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    worst_tau, worst_ext = _reference_run(follower, 300)
    assert worst_tau < 1e-9, worst_tau
    assert worst_ext < 1e-9, worst_ext


def test_step_with_a_tool_between_arm_and_fingers():
    """wipe_whiteboard's pad joints sit between the arm's and the fingers' in qpos: the state
    is gathered, not viewed, and the laws are unchanged."""
    from stages.sim.env import Env

    env = Env(get_task("wipe_whiteboard"), "nominal", render=False)
    env.reset(0, split="train")
    follower = env.follower
    assert follower._gather  # the case this test is for
    worst_tau, worst_ext = _reference_run(follower, 200)
    assert worst_tau < 1e-9 and worst_ext < 1e-9, (worst_tau, worst_ext)


def test_terms_recompute_when_the_state_is_set_by_hand():
    """Joints written directly into MjData between steps are seen: no stale M, C, g."""
    follower = Follower(scene.build_model(None), None)
    follower.reset(robot.HOME_Q, 0.02)
    for _ in range(5):
        follower.step(robot.HOME_Q, np.zeros(7), np.zeros(7), 0.02)
    follower.data.qpos[follower.qpos_idx[:7]] = robot.HOME_Q + 0.3
    q, qd = follower.q.copy(), follower.qd.copy()
    model = follower.pin_model
    expect = pin.rnea(model, model.createData(), q, qd, np.zeros(9))[:7] \
        + STIFFNESS * (robot.HOME_Q - q[:7]) \
        + critical_damping(STIFFNESS, pin.crba(model, model.createData(), q).diagonal()[:7], 1.0) \
        * (0.0 - qd[:7])
    follower.step(robot.HOME_Q, np.zeros(7), np.zeros(7), 0.02)
    limits = robot.effort_limits()
    np.testing.assert_allclose(follower.tau, np.clip(expect, -limits, limits), atol=1e-9)


def test_rigid_body_terms_agree_with_pinocchio():
    model = robot.pinocchio_model(None)
    terms = RigidBodyTerms(model)
    rng = np.random.default_rng(0)
    q, qd = pin.randomConfiguration(model), rng.normal(size=model.nv)
    terms.at(q, qd)
    data = model.createData()
    np.testing.assert_allclose(np.triu(terms.mass), np.triu(pin.crba(model, data, q)))
    # n = C qd + g, from the Coriolis matrix and gravity
    np.testing.assert_allclose(terms.nonlinear,
                               pin.computeCoriolisMatrix(model, data, q, qd) @ qd
                               + pin.computeGeneralizedGravity(model, data, q), atol=1e-10)
    before = terms.mass
    terms.at(q, qd)  # the same state: nothing recomputed
    assert terms.mass is before
    terms.at(q + 0.01, qd)
    assert terms.mass is not before
