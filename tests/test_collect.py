"""Collect: multi-rate streams with timestamps, atomic files, resume, determinism."""

import json

import h5py
import numpy as np
import pytest

from stages import collect
from stages.data import raw
from stages.errors import BadInput, UnknownName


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
    summary = json.loads((collected / "summary.json").read_text())
    assert summary["episodes"] == 2 and summary["success_rate"] == 1.0


def test_resume_rebuilds_only_the_missing_episode_identically(collected):
    path = raw.episode_path(collected / "episodes", 1)
    with h5py.File(path) as f:
        before = f["follower/tau"][:]
    path.unlink()
    (collected / "episodes" / ".episode_000001.h5.tmp-1").write_bytes(b"half a file")
    collect.run(collect.CollectConfig(episodes=2, camera_size=32), {}, collected)
    summary = json.loads((collected / "summary.json").read_text())
    assert summary["resumed"] == 1
    with h5py.File(path) as f:
        np.testing.assert_array_equal(f["follower/tau"][:], before)


def test_bad_config_names_the_field():
    with pytest.raises(UnknownName, match="shaft_in_hole"):
        collect.CollectConfig(task="nope")
    with pytest.raises(BadInput, match="episodes"):
        collect.CollectConfig(episodes=0)
