"""The MuJoCo viewer with a person's keys: ``craft collect --operator keyboard`` under Xvfb, keys
sent with xdotool, one episode recorded. Skipped where Xvfb or xdotool is missing (CI).

``CRAFT_TELEOP_SCREENSHOT=docs/img/teleop_viewer.png`` also saves the viewer's window
(ImageMagick's ``import -window ID``) while the fingers press on the carton: the guide's
screenshot.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ("Xvfb", "xdotool")
pytestmark = pytest.mark.skipif(any(shutil.which(t) is None for t in TOOLS),
                                reason="needs Xvfb and xdotool")


def free_display() -> int:
    return next(n for n in range(90, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists()
                and not Path(f"/tmp/.X{n}-lock").exists())


def wait_for(predicate, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture
def display():
    n = free_display()
    server = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: Path(f"/tmp/.X11-unix/X{n}").exists(), 20, "Xvfb")
        yield f":{n}"
    finally:
        server.terminate()
        server.wait(10)


def test_a_person_records_an_episode_in_the_viewer(display: str, tmp_path: Path) -> None:
    # the cameras render with EGL: beside the viewer's GLFW thread, GLFW offscreen is not safe
    env = {**os.environ, "DISPLAY": display, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1",
           "PYTHONPATH": str(ROOT), "CRAFT_CACHE_DIR": str(tmp_path / "cache")}

    def xdotool(*args: str) -> str:
        return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True,
                              timeout=20, check=False).stdout.strip()

    run = subprocess.Popen(
        [sys.executable, "-m", "craft_cli", "collect", "flip_carton", "--operator", "keyboard",
         "--episodes", "1", "--countdown", "0.5", "--camera-size", "32", "--json"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def viewer_window() -> str:
            if run.poll() is not None:
                raise AssertionError(f"craft collect exited: {run.communicate()[1]}")
            return xdotool("search", "--name", "MuJoCo")

        window = wait_for(viewer_window, 120, "the viewer's window").split()[0]
        xdotool("windowfocus", window)
        time.sleep(3.0)  # past the countdown
        # over the carton's near end, down to just above it, then 1 mm steps onto it (~20 N)
        # one xdotool for the lot: on a loaded machine a process per key took longer than the
        # task's 16 s time limit
        xdotool("key", "--delay", "50", *(["w"] * 10 + ["f"] * 36 + ["minus"] * 2 + ["f"] * 9))
        screenshot = os.environ.get("CRAFT_TELEOP_SCREENSHOT")
        if screenshot and shutil.which("import"):
            time.sleep(float(os.environ.get("CRAFT_TELEOP_SCREENSHOT_WAIT_S", "8")))
            subprocess.run(["import", "-window", window, screenshot], env=env, check=True)
        # keep the episode: right, again until the process ends (a key in the countdown is dropped)
        end = time.monotonic() + 120
        while run.poll() is None and time.monotonic() < end:
            xdotool("key", "Right")
            time.sleep(1.0)
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["operator"] == "human" and summary["episodes"] == 1
    assert summary["session"] in err  # the id to resume with is told
    path = Path(summary["artifact"]) / "episodes" / "episode_000000.h5"
    with h5py.File(path) as f:
        assert f.attrs["operator"] == "human" and f.attrs["ended"] == "end"
        keys = [k for _, k in json.loads(f.attrs["keys"])]
        assert keys.count("f") >= 30 and "minus" in keys and keys[-1] == "right"
        assert f["command/q"].shape[0] >= 2 and f["follower/t"][-1] > 0.1
