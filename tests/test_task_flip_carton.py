"""flip_carton (build/reset/step: test_tasks.py): the scripted operator flips it, a force-blind
sweep crushes it, an idle arm leaves it flat, and the push the operator feels is the contact
force the carton gets."""

import numpy as np
import pytest
from conftest import felt, idle_episode, scripted_episode

from stages.sim.contact import contact_force_between
from stages.sim.env import Env
from stages.tasks import get_task
from stages.tasks.flip_carton import CRUSH_N, CartonOperator

TASK = get_task("flip_carton")
SEED = 0


class _Recorder:
    """Wraps an operator; records (phase, felt force along the push, ground-truth force)."""

    def __init__(self, operator, env):
        self.operator, self.env, self.rows = operator, env, []

    def act(self, view):
        command = self.operator.act(view)
        env, state = self.env, self.env.state
        truth = contact_force_between(env.model, env.data, state.geom, state.robot_geoms)
        self.rows.append((command.phase, felt(env)[:3], truth))
        return command


def test_scripted_flip_succeeds_and_felt_push_is_the_contact_force():
    env = Env(TASK, render=False)
    env.reset(SEED, split="train")
    recorder, phases = scripted_episode(env, SEED, wrap=lambda operator: _Recorder(operator, env))
    metrics = env.metrics()
    assert env.success(), metrics
    assert metrics["tilt_deg"] < 15.0 and metrics["peak_force_n"] < CRUSH_N
    assert phases[:4] == ["approach", "descend", "advance", "pivot"] and phases[-1] == "release"
    # the tau_ext-derived force at the tcp is the contact force the carton exerts on the robot
    pivot = [(force, -truth) for phase, force, truth in recorder.rows if phase == "pivot"]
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


def test_force_blind_sweep_crushes_the_carton():
    env = Env(TASK, render=False)
    env.reset(SEED, split="train")
    scripted_episode(env, SEED, wrap=lambda good: _ForceBlind(good.pos, good.yaw, good.half,
                                                              env.follower.tcp_pos, good.rng))
    assert env.peak_force_n > CRUSH_N, env.metrics()
    assert not env.success()


@pytest.mark.parametrize("variant", TASK.variants)
def test_idle_arm_leaves_it_flat(variant):
    env = Env(TASK, variant, render=False)
    idle_episode(env, SEED, 0.0)
    assert env.metrics()["tilt_deg"] > 85.0  # lying flat, at rest
    assert not env.success()
