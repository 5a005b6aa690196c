"""Where craft export lerobot may write: --force replaces a previous export and nothing else
(never a cache), and an --out it cannot write is a named error."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_support import craft
from test_export_lerobot import make_craft_dataset

pytest.importorskip("pyarrow")  # the extra craft[lerobot] (in dev)
pytest.importorskip("av")


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return make_craft_dataset(tmp_path_factory.mktemp("craft") / "dataset.hdf5")

def test_force_never_replaces_a_cache_or_a_directory_of_anything_else(
    source: Path, tmp_path: Path, monkeypatch
) -> None:
    """--force replaces a previous export, nothing else: not a cache (its root, or a stage
    directory in it), not a directory of other files; each refusal deletes nothing."""
    cache = tmp_path / "cache"
    monkeypatch.setenv("CRAFT_CACHE_DIR", str(cache))
    built = craft("collect", "shaft_in_hole", "--episodes", "1", "--camera-size", "16")
    assert built.exit_code == 0, built.output
    before = sorted(p.relative_to(cache) for p in cache.rglob("*"))
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    for out, says in ((cache, "inside the craft cache"),
                      (cache / "collect", "inside the craft cache"),
                      (mine, "--force replaces a previous LeRobot export")):
        result = craft("export", "lerobot", str(source), "--out", str(out), "--force")
        assert result.exit_code == 2 and says in result.stderr, (out, result.stderr)
    assert sorted(p.relative_to(cache) for p in cache.rglob("*")) == before
    assert (mine / "notes.txt").read_text() == "keep me"
    policy = craft("export", "policy", "x", "--out", str(mine), "--force")
    assert policy.exit_code == 2 and (mine / "notes.txt").is_file()


def test_an_out_that_cannot_be_written_is_a_named_error(source: Path, tmp_path: Path,
                                                       monkeypatch) -> None:
    """A read-only filesystem (or a full one) under --out: one line naming --out, exit 2, not
    an internal error (root ignores permissions here, so the writer's error is injected)."""
    import errno

    from stages.data.interop import lerobot as exporter

    def read_only(*args, **kwargs):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(exporter, "export_lerobot", read_only)
    result = craft("export", "lerobot", str(source), "--out", str(tmp_path / "o"))
    assert result.exit_code == 2
    assert result.stderr.strip() == f"error: --out {tmp_path / 'o'}: cannot write there " \
        "(Read-only file system)"
