"""Collect: multi-rate streams with timestamps, atomic files, resume, determinism."""

import json

import h5py
import numpy as np
import pytest

from stages import collect
from stages.common.errors import BadInput, UnknownName
from stages.common.files import temp_name
from stages.data import raw


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("raw")
    collect.run(collect.CollectConfig(episodes=2, camera_size=32), {}, out)
    return out


def test_streams_have_their_own_rates(collected):
    path = raw.episode_path(collected / "episodes", 0)
    with h5py.File(path) as f:
        assert f.attrs["success"]
        for group, rate in (("follower", 500), ("leader", 250), ("camera/agentview", 30)):
            t = f[group]["t"][:]
            assert np.all(np.diff(t) > 0), group
            assert abs(1.0 / np.median(np.diff(t)) - rate) < 0.05 * rate, group
        assert f["camera/robot0_eye_in_hand/rgb"].shape[1:] == (32, 32, 3)
        assert f["follower/tau_ext"].shape[1] == 7
        # every stream starts at the reset and is stamped on whole physics steps
        for group in ("follower", "leader", "command", "camera/agentview"):
            t = f[group]["t"][:]
            assert t[0] == 0.0 and np.allclose(t * 1000, np.round(t * 1000)), group
        # the commands: 20 Hz, the leader's joints at those very instants, float32 as sent
        t_c, t_l = f["command/t"][:], f["leader/t"][:]
        np.testing.assert_allclose(t_c, np.arange(len(t_c)) / 20.0, atol=1e-9)
        both = t_c[::2]  # every 100 ms: on the leader's 4 ms grid too
        at = np.searchsorted(t_l, both)
        np.testing.assert_array_equal(t_l[at], both)
        np.testing.assert_array_equal(f["command/q"][::2], f["leader/q"][:][at].astype(np.float32))
        assert json.loads(f.attrs["env_args"])["rates"]["command"] == 20.0
        pose = f["follower/object_pose"][:]
        assert pose.shape[1] == 9 and np.allclose(np.linalg.norm(pose[:, 3:6], axis=1), 1.0)
    summary = json.loads((collected / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["success_rate"] == 1.0


def test_resume_rebuilds_only_the_missing_episode_identically(collected):
    path = raw.episode_path(collected / "episodes", 1)
    with h5py.File(path) as f:
        before = f["follower/tau"][:]
    path.unlink()
    temp_name(path).write_bytes(b"half a file")  # a writer killed mid-file
    collect.run(collect.CollectConfig(episodes=2, camera_size=32), {}, collected)
    summary = json.loads((collected / "summary.json").read_text())
    assert summary["resumed"] == 1
    with h5py.File(path) as f:
        np.testing.assert_array_equal(f["follower/tau"][:], before)


def test_perturbed_demos_record_the_operators_command_and_recover(collected, tmp_path):
    """DART-style: noise on the joint targets sent, its own stream (the scene is the same), the
    command the operator sent as the label, and the operator still succeeds from where the
    noise takes the arm."""
    sigma = 0.003
    collect.run(collect.CollectConfig(episodes=1, camera_size=32, perturb_rad=sigma), {}, tmp_path)
    with h5py.File(raw.episode_path(tmp_path / "episodes", 0)) as f, \
            h5py.File(raw.episode_path(collected / "episodes", 0)) as plain:
        assert f.attrs["success"] and f.attrs["perturb_rad"] == sigma
        np.testing.assert_array_equal(f["follower/object_pose"][0], plain["follower/object_pose"][0])
        noise = f["command/sent_q"][:] - f["command/q"][:]
        assert noise.shape[1] == 7 and abs(noise.std() / sigma - 1) < 0.2
        assert abs(noise.mean()) < sigma / 5  # zero-mean: the label is not biased by it
        assert "sent_q" not in plain["command"]
        n = min(len(f["follower/q"]), len(plain["follower/q"]))
        assert np.abs(f["follower/q"][:n] - plain["follower/q"][:n]).max() > sigma / 3
    assert json.loads((tmp_path / "summary.json").read_text())["success_rate"] == 1.0
    with pytest.raises(BadInput, match="perturb_rad"):
        collect.CollectConfig(perturb_rad=0.5)


def test_the_search_is_a_setting_of_the_insertions_collect(tmp_path):
    collect.run(collect.CollectConfig(episodes=1, camera_size=16, search="field"), {}, tmp_path)
    with h5py.File(raw.episode_path(tmp_path / "episodes", 0)) as f:
        assert f.attrs["success"] and f.attrs["search"] == "field"
    with pytest.raises(BadInput, match="the wipe_whiteboard operator does not search a face"):
        collect.CollectConfig(task="wipe_whiteboard", search="field")
    with pytest.raises(BadInput, match="search"):
        collect.CollectConfig(search="zigzag")


def test_a_smooth_perturbation_is_an_ou_process_of_the_same_std():
    tau, dt, sigma = 0.5, 0.05, 0.003
    draw = collect.Perturbation(np.random.default_rng(0), sigma, tau, dt, 7)
    x = np.array([draw() for _ in range(20000)])
    assert abs(x.std() / sigma - 1) < 0.05
    lag1 = np.mean([np.corrcoef(x[:-1, j], x[1:, j])[0, 1] for j in range(7)])
    assert abs(lag1 - np.exp(-dt / tau)) < 0.02  # smooth: no jump from tick to tick
    white = collect.Perturbation(np.random.default_rng(0), sigma, 0.0, dt, 7)
    w = np.array([white() for _ in range(20000)])
    assert abs(np.corrcoef(w[:-1, 0], w[1:, 0])[0, 1]) < 0.03


def test_bad_config_names_the_field():
    with pytest.raises(UnknownName, match="shaft_in_hole"):
        collect.CollectConfig(task="nope")
    with pytest.raises(BadInput, match="episodes"):
        collect.CollectConfig(episodes=0)
    with pytest.raises(BadInput, match="rate_hz = 30.*whole number"):
        collect.CollectConfig(rate_hz=30.0)  # 33.3 ms is not a whole number of 1 ms steps
