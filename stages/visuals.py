"""Seeded randomisation of what the cameras see: lights, colours, the table's texture tint.

Values are drawn around the model's *compiled* values (remembered on first use), so an
episode's look depends only on its seed, never on the episodes before it.
"""

from __future__ import annotations

import weakref

import numpy as np

# the compiled look of each live model; weak keys, so a freed model's entry goes with it
_BASE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _base(model) -> dict[str, np.ndarray]:
    if model not in _BASE:
        _BASE[model] = {"light_diffuse": model.light_diffuse.copy(),
                        "light_pos": model.light_pos.copy(),
                        "geom_rgba": model.geom_rgba.copy(), "mat_rgba": model.mat_rgba.copy()}
    return _BASE[model]


def jitter_lights(model, rng: np.random.Generator, brightness: float = 0.25,
                  shift_m: float = 0.3) -> None:
    """Scale every light's diffuse by 1 ± ``brightness`` and move it by up to ``shift_m``."""
    base = _base(model)
    n = model.nlight
    model.light_diffuse[:] = base["light_diffuse"] * rng.uniform(1 - brightness, 1 + brightness, (n, 1))
    model.light_pos[:] = base["light_pos"] + rng.uniform(-shift_m, shift_m, (n, 3))


def jitter_rgba(model, geom_ids: list[int], rng: np.random.Generator, amount: float = 0.12,
                rgb: tuple[float, float, float] | None = None) -> None:
    """Tint geoms: one random offset of up to ``amount`` per channel, or set ``rgb`` first."""
    base = _base(model)
    colour = np.asarray(rgb) if rgb is not None else None
    offset = rng.uniform(-amount, amount, 3)
    for gid in geom_ids:
        start = colour if colour is not None else base["geom_rgba"][gid, :3]
        model.geom_rgba[gid, :3] = np.clip(start + offset, 0.0, 1.0)


def jitter_material(model, name: str, rng: np.random.Generator, amount: float = 0.15) -> None:
    """Tint a material (e.g. the table's texture) by up to ``amount`` per channel."""
    import mujoco

    mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, name)
    base = _base(model)["mat_rgba"][mid, :3]
    model.mat_rgba[mid, :3] = np.clip(base + rng.uniform(-amount, amount, 3), 0.0, 2.0)


def geoms_of_body(model, body_name: str) -> list[int]:
    """Ids of the geoms of one body."""
    bid = model.body(body_name).id
    return [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid]
