"""The cache against damage it did not make: a manifest field that lies, a stage directory that
is a link, a cache it cannot change."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_cache import Cfg, FakeStage

from craft_cli.cache.store import Cache
from stages.common.errors import BadInput


@pytest.fixture
def cache(tmp_path: Path) -> Cache:
    return Cache(tmp_path / "cache")


def test_a_manifest_whose_total_is_not_a_count_is_listed_and_flagged(cache: Cache) -> None:
    """One edited manifest ("total_bytes": "lots") neither breaks `cache ls` nor passes verify."""
    a = cache.run("fake", FakeStage(), Cfg(n=1), {})
    b = cache.run("fake", FakeStage(), Cfg(n=2), {})
    manifest = json.loads((a.path / "manifest.json").read_text())
    (a.path / "manifest.json").write_text(json.dumps({**manifest, "total_bytes": "lots"}))
    sizes = {e.key: e.size for e in cache.entries()}
    assert sizes[a.key] == 0 and sizes[b.key] > 0
    _, problems = cache.verify(quarantine=False)
    assert {p.entry: p.message for p in problems} == {
        f"fake/{a.key[:16]}": f"manifest total_bytes 'lots' != its files' "
                              f"{manifest['total_bytes']} bytes"}


def test_a_stage_directory_that_is_a_link_is_refused_before_any_work(cache: Cache,
                                                                    tmp_path: Path) -> None:
    """Artifacts published through a linked stage directory would be flagged by verify every
    time (they lead out of the cache); the run is refused, naming the link, and runs nothing."""
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    cache.ensure_root()
    (cache.root / "fake").symlink_to(elsewhere, target_is_directory=True)
    stage = FakeStage()
    with pytest.raises(BadInput, match="a link .* not a directory of the cache"):
        cache.run("fake", stage, Cfg(), {})
    assert stage.calls == 0 and not any(elsewhere.iterdir())


def test_verify_on_a_cache_it_cannot_change_still_names_every_corrupt_entry(
        cache: Cache, monkeypatch) -> None:
    """A read-only cache: the corrupt entry cannot be set aside, and is named with why."""
    import errno

    out = cache.run("fake", FakeStage(), Cfg(), {})
    (out.path / "data.txt").write_text("9\n")

    def read_only(src, dst):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr("craft_cli.cache.maintenance.os.replace", read_only)
    checked, problems = cache.verify()
    assert checked == 1 and [p.entry for p in problems] == [f"fake/{out.key[:16]}"]
    assert problems[0].moved_to is None
    assert problems[0].kept_because == "Read-only file system" and out.path.is_dir()
