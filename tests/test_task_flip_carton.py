"""flip_carton: builds and steps, the scripted operator flips it, a force-blind sweep crushes it,
and the push the operator feels is the contact force the carton gets."""

import numpy as np
import pytest

from stages import seeds
from stages.env import Env
from stages.kinematics import felt_force
from stages.tasks import get_task
from stages.tasks.flip_carton import CRUSH_N, CartonOperator, robot_contact_force
from stages.teleop import run_episode

SEED = 0


@pytest.fixture(scope="module")
def task():
    return get_task("flip_carton")


@pytest.mark.parametrize("variant", ["nominal", "ood-object"])
def test_builds_resets_steps_without_nan(task, variant):
    env = Env(task, variant, camera_size=32)
    obs = env.reset(1)
    action = np.r_[obs["robot0_joint_pos"], 0.0]
    for _ in range(5):
        obs = env.step(action, 0.05)
    assert all(np.all(np.isfinite(v)) for v in obs.values())
    assert obs["agentview_image"].std() > 0
    assert env.metrics()["tilt_deg"] > 85.0  # lying flat, at rest
    assert not env.success()
    env.close()


class _Recorder:
    """Wraps an operator; records (phase, felt force along the push, ground-truth force)."""

    def __init__(self, operator, env):
        self.operator, self.env, self.rows = operator, env, []

    def act(self, view):
        command = self.operator.act(view)
        env = self.env
        felt = felt_force(env.kinematics.jacobian(env.follower.q), env.follower.tau_ext)[:3]
        self.rows.append((command.phase, felt, robot_contact_force(env)))
        return command


def test_scripted_flip_succeeds_and_felt_push_is_the_contact_force(task):
    env = Env(task, render=False)
    env.reset(SEED, split="train")
    operator = task.make_operator(env, seeds.rng("train", SEED, seeds.OPERATOR))
    recorder = _Recorder(operator, env)
    streams = run_episode(env, recorder, record=False)
    metrics = env.metrics()
    assert env.success(), metrics
    assert metrics["tilt_deg"] < 15.0 and metrics["peak_force_n"] < CRUSH_N
    phases = [p for _, p in streams.phases]
    assert phases[:4] == ["approach", "descend", "advance", "pivot"] and phases[-1] == "release"
    # the tau_ext-derived force at the tcp is the contact force the carton exerts on the robot
    pivot = [(felt, -truth) for phase, felt, truth in recorder.rows if phase == "pivot"]
    felt, truth = map(np.array, zip(*pivot, strict=True))
    hard = np.argmax(np.linalg.norm(truth, axis=1))
    assert np.linalg.norm(truth[hard]) > 3.0
    assert np.linalg.norm(felt[hard] - truth[hard]) < 0.2 * np.linalg.norm(truth[hard]) + 0.3
    # and it vanishes once the carton has fallen onto the stop and the finger has let go
    released = [np.linalg.norm(f) for phase, f, _ in recorder.rows[-50:] if phase == "release"]
    assert released and max(released) < 0.3


class _ForceBlind(CartonOperator):
    """Sweeps the arc to past vertical at a fixed press depth, ignoring what it feels."""

    def act(self, view):
        if self.phase == "pivot":
            self.phi = min(self.phi + self.OMEGA * 0.01, np.radians(100.0))
            self.press = 0.006
            if self.phi >= np.radians(100.0):
                self._release(view.time_s)
            return self._cmd(*self._arc())
        return super().act(view)


def test_force_blind_sweep_crushes_the_carton(task):
    env = Env(task, render=False)
    env.reset(SEED, split="train")
    good = task.make_operator(env, seeds.rng("train", SEED, seeds.OPERATOR))
    blind = _ForceBlind(good.pos, good.yaw, good.half, env.follower.tcp_pos, good.rng)
    run_episode(env, blind, record=False)
    assert env.peak_force_n > CRUSH_N, env.metrics()
    assert not env.success()


def test_idle_arm_leaves_it_flat(task):
    env = Env(task, render=False)
    env.reset(SEED, split="train")
    obs = env.observe()
    env.step(np.r_[obs["robot0_joint_pos"], 0.0], 1.0)
    assert env.metrics()["tilt_deg"] > 85.0
    assert not env.success()
