"""One episode of a dataset as a self-contained HTML page: what ``craft view`` writes.

The cameras' frames under a time slider (and a play button), and on the same time axis the
joint positions, the joint torque, the external torque, the actions and, where the recording
has them, the operator's phases (shaded, named): what LeRobot's ``lerobot-dataset-viz`` and
robomimic's ``playback_dataset`` show of a demonstration, without a server or a download. The
page carries its data (frames as PNG, signals as JSON) and draws itself with a few lines of
JavaScript on canvases; it works opened from disk.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stages.common.errors import BadInput
from stages.common.files import write_text_atomic
from stages.data import schema
from stages.data.files import attr_text, demo_sort_key

MAX_FRAMES = 240  # frames embedded per camera (every k-th beyond): the page stays a few MB
SIGNALS = (  # (obs key or "actions", title, unit)
    ("robot0_joint_pos", "joint positions q", "rad"),
    ("robot0_joint_torque", "joint torque τ (CRAFT's proprioception)", "N·m"),
    ("robot0_tau_ext", "external torque τ_ext (the observer's)", "N·m"),
    ("actions", "actions a_k (7 joint targets + gripper)", "rad, m"),
)


def episode_names(path: Path) -> list[str]:
    """The demos of a dataset file, in index order."""
    import h5py

    with h5py.File(path, "r") as f:
        return sorted(f[schema.DATA].keys(), key=demo_sort_key)


def write_episode_page(path: Path, out: Path, episode: int = 0,
                       phases: Sequence[tuple[float, str]] | None = None) -> Path:
    """Write the page of demo number ``episode`` (its index in order) of the dataset file
    ``path`` to ``out``; ``phases``: (start time [s], name) of the operator's phases, when the
    recording is at hand. BadInput naming the demos there are for an episode out of range."""
    import h5py

    names = episode_names(path)
    if not 0 <= episode < len(names):
        raise BadInput(f"--episode {episode}: {path} has {len(names)} episode(s), 0 to "
                       f"{len(names) - 1}")
    name = names[episode]
    with h5py.File(path, "r") as f:
        demo = f[f"{schema.DATA}/{name}"]
        env_args = json.loads(attr_text(f[schema.DATA].attrs.get("env_args", "{}")))
        t = np.asarray(demo[schema.TIMESTAMPS][()], dtype=float)
        signals = []
        for key, title, unit in SIGNALS:
            ds = demo.get(schema.ACTIONS) if key == "actions" else demo.get(f"{schema.OBS}/{key}")
            if ds is not None:
                signals.append({"title": title, "unit": unit,
                                "values": np.round(np.asarray(ds[()], float), 5).T.tolist()})
        step = max(1, int(np.ceil(len(t) / MAX_FRAMES)))
        cameras = {key: [_png(frame) for frame in demo[f"{schema.OBS}/{key}"][::step]]
                   for key in schema.OBS_IMAGE_KEYS if f"{schema.OBS}/{key}" in demo}
        attrs = {k: attr_text(demo.attrs[k]) for k in ("task", "instruction", "seed", "success",
                                                       "operator") if k in demo.attrs}
    if not cameras and not signals:
        raise BadInput(f"{path} {name}: no camera and no signal to show")
    data = {"t": np.round(t, 4).tolist(), "frame_t": np.round(t[::step], 4).tolist(),
            "cameras": cameras, "signals": signals,
            "phases": [[float(s), str(p)] for s, p in (phases or [])]}
    title = f"{path.name} · {name}"
    facts = {"episode": f"{episode} ({name}) of {len(names)}", **attrs,
             "steps": str(len(t)), "duration": f"{t[-1] - t[0]:.2f} s" if len(t) else "0 s",
             "rate": f"{env_args.get('rate_hz', '?')} Hz",
             "phases": ", ".join(p for _, p in phases) if phases else "not recorded here"}
    write_text_atomic(Path(out), _PAGE.replace("{{TITLE}}", html.escape(title))
                      .replace("{{FACTS}}", "".join(
                          f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"
                          for k, v in facts.items()))
                      .replace("{{DATA}}", json.dumps(data, separators=(",", ":"))
                               .replace("</", "<\\/")))
    return Path(out)


def _png(frame: Any) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(frame, np.uint8)).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode()


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{{TITLE}}</title>
<style>
body { font: 14px system-ui, sans-serif; margin: 16px; color: #222; }
h1 { font-size: 18px; margin: 0 0 8px; }
table { border-collapse: collapse; margin-bottom: 10px; }
th, td { text-align: left; padding: 1px 10px 1px 0; } th { color: #666; font-weight: normal; }
#cams { display: flex; gap: 12px; align-items: flex-end; }
#cams figure { margin: 0; } #cams img { width: 256px; image-rendering: pixelated; }
#cams figcaption { color: #666; font-size: 12px; }
#controls { margin: 8px 0; display: flex; gap: 10px; align-items: center; }
#slider { width: 520px; } canvas { display: block; margin-top: 6px; }
</style></head>
<body>
<h1>{{TITLE}}</h1>
<table>{{FACTS}}</table>
<div id="cams"></div>
<div id="controls"><button id="play">play</button><input id="slider" type="range" min="0"
value="0"><span id="time"></span></div>
<div id="plots"></div>
<script>
const D = {{DATA}};
const COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
                 "#7f7f7f"];
const W = 900, H = 170, L = 60, R = 150, T = 22, B = 28;
const t0 = D.t[0], t1 = D.t[D.t.length - 1] || t0 + 1;
const x = (t) => L + (W - L - R) * (t - t0) / Math.max(t1 - t0, 1e-9);
const cams = document.getElementById("cams"), slider = document.getElementById("slider");
const imgs = {};
for (const [key, frames] of Object.entries(D.cameras)) {
  const fig = document.createElement("figure"), img = document.createElement("img");
  const cap = document.createElement("figcaption"); cap.textContent = key;
  fig.append(img, cap); cams.append(fig); imgs[key] = img;
}
slider.max = Math.max(D.frame_t.length - 1, 0);
const plots = [];
for (const s of D.signals) {
  const c = document.createElement("canvas"); c.width = W; c.height = H;
  document.getElementById("plots").append(c);
  const all = s.values.flat(), lo = Math.min(...all), hi = Math.max(...all);
  plots.push({c, s, lo, hi: hi > lo ? hi : lo + 1});
}
function draw(tNow) {
  for (const {c, s, lo, hi} of plots) {
    const g = c.getContext("2d"), y = (v) => T + (H - T - B) * (1 - (v - lo) / (hi - lo));
    g.clearRect(0, 0, W, H);
    D.phases.forEach(([start, name], i) => {
      const end = i + 1 < D.phases.length ? D.phases[i + 1][0] : t1;
      g.fillStyle = i % 2 ? "#f3f3f3" : "#e8eef7"; g.fillRect(x(start), T, x(end) - x(start), H - T - B);
      g.fillStyle = "#777"; g.font = "11px sans-serif"; g.fillText(name, x(start) + 3, T + 11);
    });
    g.strokeStyle = "#999"; g.strokeRect(L, T, W - L - R, H - T - B);
    g.fillStyle = "#222"; g.font = "12px sans-serif"; g.fillText(s.title + " [" + s.unit + "]", L, 14);
    g.fillStyle = "#666"; g.font = "11px sans-serif";
    g.fillText(hi.toPrecision(3), 4, T + 8); g.fillText(lo.toPrecision(3), 4, H - B);
    g.fillText(t0.toFixed(1) + " s", L, H - 10); g.fillText(t1.toFixed(1) + " s", W - R - 30, H - 10);
    s.values.forEach((row, j) => {
      g.strokeStyle = COLOURS[j % COLOURS.length]; g.beginPath();
      row.forEach((v, k) => (k ? g.lineTo(x(D.t[k]), y(v)) : g.moveTo(x(D.t[k]), y(v))));
      g.stroke();
      g.fillStyle = COLOURS[j % COLOURS.length]; g.fillRect(W - R + 10, T + 4 + 13 * j, 10, 3);
      g.fillStyle = "#444"; g.fillText(row.length === D.t.length ? "dim " + j : "", W - R + 24, T + 9 + 13 * j);
    });
    g.strokeStyle = "#000"; g.beginPath(); g.moveTo(x(tNow), T); g.lineTo(x(tNow), H - B); g.stroke();
  }
}
function show(i) {
  for (const [key, img] of Object.entries(imgs)) img.src = "data:image/png;base64," + D.cameras[key][i];
  const tNow = D.frame_t[i] ?? t0;
  document.getElementById("time").textContent = tNow.toFixed(2) + " s";
  draw(tNow);
}
let timer = null;
document.getElementById("play").onclick = () => {
  if (timer) { clearInterval(timer); timer = null; return; }
  timer = setInterval(() => { slider.value = (+slider.value + 1) % (+slider.max + 1); show(+slider.value); }, 100);
};
slider.oninput = () => show(+slider.value);
show(0);
document.body.dataset.drawn = String(plots.length);
</script></body></html>
"""
