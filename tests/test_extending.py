"""The steps of docs/ARCHITECTURE.md's "Adding an action head" and "Adding a task", followed
literally: a toy head registered here trains, saves, loads and samples; a toy task registered
here is collected by its scripted operator and converted into a dataset."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from policy_data import make_dataset
from torch import nn

from stages import collect, convert, tasks
from stages.data import schema
from stages.data.validate import validate_dataset
from stages.policy import heads, variants
from stages.policy.checkpoint import load_policy
from stages.sim import scene
from stages.sim.env import Env
from stages.sim.kinematics import GRIPPER_DOWN
from stages.sim.teleop import OperatorCommand, OperatorView
from stages.tasks.base import EpisodeState, Task
from stages.tasks.operator import ScriptedOperator
from stages.train import TrainConfig, run


class MeanHead(nn.Module):
    """A toy backbone: the chunk regressed from the context tokens' mean, squared error."""

    def __init__(self, action_dim: int, horizon: int, d_model: int):
        super().__init__()
        self.action_dim, self.horizon = action_dim, horizon
        self.net = nn.Sequential(nn.Linear(d_model, d_model), nn.GELU(),
                                 nn.Linear(d_model, horizon * action_dim))

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        return self.net(context.mean(dim=1)).unflatten(-1, (self.horizon, self.action_dim))

    def draw(self, b: int, generator: torch.Generator | None) -> dict[str, torch.Tensor]:
        return {}  # nothing random in its loss

    def error(self, context: torch.Tensor, actions: torch.Tensor, draws: dict) -> torch.Tensor:
        return (self(context) - actions).square().mean(dim=-1)  # (B, H)

    @torch.no_grad()
    def sample(self, context: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return self(context)


@pytest.fixture
def registry(monkeypatch: pytest.MonkeyPatch):
    """The head registry as it is, restored after the test."""
    monkeypatch.setattr(heads, "HEADS", dict(heads.HEADS))
    monkeypatch.setattr(variants, "POLICIES", list(variants.POLICIES))


def test_a_registered_action_head_trains_saves_and_samples(tmp_path: Path, registry) -> None:
    heads.register_head("mean", lambda cfg: MeanHead(cfg.action_dim, cfg.horizon, cfg.d_model))
    with pytest.raises(ValueError, match="exists"):
        heads.register_head("mean", lambda cfg: MeanHead(cfg.action_dim, cfg.horizon, 8))
    make_dataset(tmp_path / "dataset.hdf5", demos=2, steps=30, size=32, valid=1)
    config = TrainConfig(policy="mean", variant="base", steps=60, batch_size=8, chunk=4, lr=3e-3,
                         warmup_steps=2, checkpoints=2, reliance_windows=2)
    out = run(config, {"dataset": tmp_path / "dataset.hdf5"}, tmp_path / "out", threads=1)
    records = (out / "metrics.jsonl").read_text().splitlines()
    losses = [json.loads(x)["task_loss"] for x in records]
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:5])  # it learns

    policy = load_policy(out)
    assert type(policy.net.expert) is MeanHead and policy.meta["policy"] == "mean"
    rng = np.random.default_rng(0)
    obs = {k: rng.normal(size=d).astype(np.float32) for k, d in schema.OBS_LOWDIM_KEYS.items()}
    obs.update({k: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
                for k in schema.OBS_IMAGE_KEYS})
    policy.reset(seed=0)
    q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])  # a pose of the arm's workspace
    obs["robot0_joint_pos"] = q.astype(np.float32)
    chunk = policy.predict(obs, last_command=np.r_[q, 0.02])  # ee: solved from the command
    assert chunk.shape == (4, 8) and np.isfinite(chunk).all()
    with pytest.raises(Exception, match="unknown policy 'median'"):
        dataclasses.replace(config, policy="median")


# --- adding a task ----------------------------------------------------------------------------

PUCK_HALF_M = (0.02, 0.02, 0.01)  # [m] the puck's half sizes: it lies on the table


@dataclasses.dataclass
class TouchPuck(Task[EpisodeState]):
    """A toy task: bring the tool down onto a puck placed at a seeded spot."""

    object_body: str = "puck"

    def add_objects(self, spec, variant: str) -> None:
        body = spec.worldbody.add_body(name=self.object_body, mocap=True)
        body.add_geom(name="puck_geom", type=mujoco.mjtGeom.mjGEOM_BOX,
                      pos=[0.0, 0.0, PUCK_HALF_M[2]], size=list(PUCK_HALF_M),
                      rgba=[0.8, 0.2, 0.2, 1.0], contype=scene.WORLD_CONTYPE,
                      conaffinity=scene.WORLD_CONTYPE)

    def place(self, env: Env, rng: np.random.Generator) -> EpisodeState:
        pos = np.array([rng.uniform(0.45, 0.5), rng.uniform(-0.05, 0.05), 0.0])
        yaw = float(rng.uniform(-0.3, 0.3))
        env.place_mocap(self.object_body, pos, yaw)
        return EpisodeState(pos=pos, yaw=yaw)

    def gap_m(self, env: Env) -> tuple[float, float]:
        """(xy distance, height above the puck's top) of the tcp [m]."""
        tcp, puck = env.follower.tcp_pos, env.state.pos
        return float(np.hypot(*(tcp[:2] - puck[:2]))), float(tcp[2] - 2 * PUCK_HALF_M[2])

    def success(self, env: Env) -> bool:
        xy, z = self.gap_m(env)
        return xy < 0.01 and z < 0.03

    def metrics(self, env: Env) -> dict[str, float]:
        xy, z = self.gap_m(env)
        return {"xy_m": xy, "height_m": z}

    def make_operator(self, env: Env, rng: np.random.Generator) -> TouchOperator:
        return TouchOperator(env.state.pos, env.follower.tcp_pos, rng)


class TouchOperator(ScriptedOperator):
    """Above the puck in 1.5 s, down to 2 cm over its top in 1 s, hold, done."""

    def __init__(self, puck: np.ndarray, tcp_start: np.ndarray, rng: np.random.Generator):
        super().__init__(tcp_start, rng)
        self.above = np.r_[puck[:2], 0.12]
        self.touch = np.r_[puck[:2], 2 * PUCK_HALF_M[2] + 0.02]

    def act(self, view: OperatorView) -> OperatorCommand:
        t = view.time_s
        if self.phase == "approach":
            goal = self.from_start(self.above, self.share(t, 1.5))
            if t - self.t_phase > 1.5:
                self.goto("descend", t)
        else:
            s = self.share(t, 1.0)
            goal = (1 - s) * self.above + s * self.touch
        return self.command(goal, GRIPPER_DOWN, 0.0, done=t - self.t_phase > 1.5
                            and self.phase == "descend")


def test_a_registered_task_is_collected_and_converted(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    task = TouchPuck(name="touch_puck", instruction="touch the puck", max_duration_s=6.0)
    monkeypatch.setitem(tasks.TASKS, task.name, task)
    raw_dir = collect.run(collect.CollectConfig(task="touch_puck", episodes=2, camera_size=32),
                          {}, tmp_path / "raw")
    summary = json.loads((raw_dir / "summary.json").read_text())
    assert summary["success_rate"] == 1.0, summary  # its operator does the task
    out = convert.run(convert.ConvertConfig(image_size=32, valid_fraction=0.0),
                      {"raw": raw_dir}, tmp_path / "dataset")
    info = validate_dataset(out)
    assert info.env_args["task"] == "touch_puck" and len(info.demos) == 2
