"""docs/cli.md is the app's own reference, current: regenerate it with
``python -m craft_cli.reference > docs/cli.md``."""

from __future__ import annotations

from pathlib import Path

from craft_cli.reference import reference

ROOT = Path(__file__).resolve().parents[1]


def test_the_cli_reference_in_docs_is_current() -> None:
    text = reference()
    for command in ("craft train", "craft collect", "craft cache gc", "craft export lerobot"):
        assert f"## {command}\n" in text
    assert "| `--batch-size` | int | `32` |" in text and "**Optimisation**" in text
    assert (ROOT / "docs" / "cli.md").read_text() == text, (
        "docs/cli.md is stale: python -m craft_cli.reference > docs/cli.md")


def test_the_readme_is_short_and_every_link_of_the_docs_resolves() -> None:
    import re

    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 220
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" in target:
                continue
            assert (page.parent / target).exists(), f"{page.name}: broken link {target}"
