"""The one atomic writer (stages.common.files): whole or absent, one temp-name convention."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from craft_cli.cache.files import is_temp
from stages.common.files import (
    atomic_dir,
    atomic_file,
    is_temp_name,
    stale_temps,
    temp_name,
    write_bytes_atomic,
    write_json_atomic,
)


def test_temp_names_are_hidden_unique_and_recognised_by_the_cache(tmp_path: Path) -> None:
    a, b = temp_name(tmp_path / "dataset.hdf5"), temp_name(tmp_path / "dataset.hdf5")
    assert a != b and a.parent == tmp_path and a.name.startswith(".dataset.hdf5.tmp-")
    assert is_temp_name(a.name) and is_temp(a.name)
    for name in ("dataset.hdf5", ".hidden", "x.tmp", "step_0000002", "notes.tmp-draft"):
        assert not is_temp_name(name) and not is_temp(name)
    a.write_bytes(b"half")
    (tmp_path / "dataset.hdf5").write_bytes(b"whole")
    assert stale_temps(tmp_path / "dataset.hdf5") == [a]


def test_a_failed_write_leaves_the_target_as_it_was_and_no_temp(tmp_path: Path) -> None:
    path = tmp_path / "config.json"
    write_json_atomic(path, {"b": 1, "a": [1, 2]})
    assert path.read_text() == json.dumps({"a": [1, 2], "b": 1}, indent=2) + "\n"
    with pytest.raises(RuntimeError), atomic_file(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed")
    assert json.loads(path.read_text()) == {"a": [1, 2], "b": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.json"]
    with pytest.raises(OSError, match=r"missing/config.json'$"):  # it names the target
        write_bytes_atomic(tmp_path / "missing" / "config.json", b"x")


def test_a_directory_appears_whole(tmp_path: Path) -> None:
    final = tmp_path / "step_0000002"
    with pytest.raises(RuntimeError), atomic_dir(final) as tmp:
        (tmp / "model.safetensors").write_bytes(b"half")
        raise RuntimeError("killed")
    assert not final.exists() and not list(tmp_path.iterdir())
    with atomic_dir(final) as tmp:
        (tmp / "model.safetensors").write_bytes(b"whole")
    assert (final / "model.safetensors").read_bytes() == b"whole"
    assert [p.name for p in tmp_path.iterdir()] == ["step_0000002"]
