"""`craft view`: one episode of a dataset as a self-contained HTML page, on a dataset the
project collected (its phases from the recording) and on an imported robomimic file; the page
opened in headless Chromium draws itself (where Chromium is installed)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from test_import import MAP, robomimic_file
from typer.testing import CliRunner

from craft_cli.app import app


def craft(cache: Path, *args: str):
    result = CliRunner().invoke(app, ["--cache-dir", str(cache), *args])
    return result


def page_data(page: Path) -> dict:
    text = page.read_text()
    return json.loads(text.split("const D = ", 1)[1].split(";\n", 1)[0].replace("<\\/", "</"))


def open_in_chromium(page: Path, tmp_path: Path, signals: int) -> None:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no Chromium here to open the page in")
    head = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--window-size=1000,1100"]
    dom = subprocess.run([*head, "--dump-dom", page.as_uri()], capture_output=True, text=True,
                         timeout=120, check=False).stdout
    assert f'data-drawn="{signals}"' in dom  # its script ran to the end, every plot drawn
    shot = tmp_path / "page.png"
    subprocess.run([*head, f"--screenshot={shot}", page.as_uri()], capture_output=True,
                   timeout=120, check=False)
    from PIL import Image

    pixels = np.asarray(Image.open(shot).convert("L"))
    assert pixels.std() > 10  # not a blank page


def test_view_shows_a_collected_episode_with_its_phases(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    raw = craft(cache, "collect", "shaft_in_hole", "--episodes", "2", "--camera-size", "16")
    assert raw.exit_code == 0, raw.output
    converted = craft(cache, "convert", raw.stdout.strip().splitlines()[-1], "--image-size", "16")
    assert converted.exit_code == 0, converted.output
    key = Path(converted.stdout.strip().splitlines()[-1]).name[:8]
    viewed = craft(cache, "view", key, "--episode", "1", "--out", str(tmp_path / "v.html"),
                   "--json")
    assert viewed.exit_code == 0, viewed.output
    assert json.loads(viewed.stdout)["phases"] >= 3  # approach, descend, search, ...
    data = page_data(tmp_path / "v.html")
    assert set(data["cameras"]) == {"agentview_image", "robot0_eye_in_hand_image"}
    assert len(data["cameras"]["agentview_image"]) == len(data["frame_t"]) > 10
    titles = [s["title"] for s in data["signals"]]
    assert len(titles) == 4 and titles[1].startswith("joint torque")
    assert len(data["signals"][0]["values"]) == 7 and len(data["signals"][3]["values"]) == 8
    assert [p[1] for p in data["phases"]][:2] == ["approach", "descend"]
    bad = craft(cache, "view", key, "--episode", "2")
    assert bad.exit_code == 2 and "has 2 episode(s), 0 to 1" in bad.output
    open_in_chromium(tmp_path / "v.html", tmp_path, 4)


def test_view_shows_an_imported_robomimic_episode(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    robomimic_file(tmp_path / "mine.hdf5")
    imported = craft(cache, "convert", "--from", "robomimic", str(tmp_path / "mine.hdf5"), *MAP,
                     "--instruction", "insert the peg", "--rate", "20", "--image-size", "32")
    assert imported.exit_code == 0, imported.output
    dataset = imported.stdout.strip().splitlines()[-1]
    viewed = craft(cache, "view", dataset, "--out", str(tmp_path / "r.html"), "--json")
    assert viewed.exit_code == 0, viewed.output
    assert json.loads(viewed.stdout)["phases"] == 0  # none recorded: the page says so
    data = page_data(tmp_path / "r.html")
    assert list(data["cameras"]) == ["agentview_image"] and data["phases"] == []
    assert [s["title"].split()[0] for s in data["signals"]] == ["joint", "joint", "actions"]
    assert "not recorded here" in (tmp_path / "r.html").read_text()
    open_in_chromium(tmp_path / "r.html", tmp_path, 3)
