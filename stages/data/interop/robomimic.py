"""Another recorder's demos in robomimic's convention, read for ``craft convert --from robomimic``.

robomimic's convention (what its own tools write and read)::

    /data                  attrs: total, env_args (JSON: env_name, env_kwargs.control_freq, ...)
    /data/demo_<i>         attrs: num_samples (and whatever the recorder adds)
      actions              [T, A]
      obs/<key>            [T, ...]   the recorder's own key names (images uint8 [T, H, W, 3])
      rewards, dones       [T]        (optional here)
      next_obs, states     ignored
    /mask/<split>          demo names (optional; craft keeps ``train`` and ``valid``)

None of craft's own attributes is expected (no schema_version, timestamps, statistics, task,
instruction, seed or operator). ``obs_map`` names the file's key of a craft obs key
(``robot0_joint_torque`` -> ``joint_effort``); a craft key without an entry is looked up under
its own name. The optional streams of :mod:`stages.data.schema` the file lacks are named, not
invented. :func:`inspect` reads the structure only (so the command can refuse bad input
before any work); :func:`read_demo` reads one demo's arrays as craft stores them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stages.common.errors import BadInput
from stages.data import schema
from stages.data.files import attr_text, demo_sort_key, one_line, open_hdf5
from stages.data.images import resize_images

FORMAT = "robomimic"
OPERATOR = "imported"  # the operator attr of a demo whose file names none


@dataclass(frozen=True)
class Source:
    """What :func:`inspect` learned about a robomimic file."""

    path: Path
    env_args: dict[str, Any]  # the file's own (empty when absent or not a JSON object)
    keys: dict[str, str]  # craft obs key -> the file's obs key, for every stream the file has
    missing: tuple[str, ...]  # the optional streams it lacks (schema order)
    demos: tuple[str, ...]  # every demo group, in index order
    splits: dict[str, str]  # demo -> "train" | "valid" from the file's masks ({}: it has none)
    rate_hz: float  # the policy rate: --rate, else the file's env_args
    has_timestamps: bool  # every demo holds a ``timestamps`` dataset
    unused: tuple[str, ...] = ()  # the first demo's obs keys no craft key reads (not imported)

    @property
    def left_out(self) -> tuple[str, ...]:
        """Demos in neither of the file's train and valid masks (not imported)."""
        return tuple(d for d in self.demos if self.splits and d not in self.splits)


def parse_map(pairs: tuple[str, ...] | list[str] | None, value_name: str = "OBSKEY",
              whose: str = "the file's") -> dict[str, str]:
    """``("KEY=OBSKEY", ...)`` -> {craft obs key: the file's key}; BadInput naming an item that
    is not ``KEY=OBSKEY``, a KEY that is no craft obs key, or a KEY mapped twice.
    (``value_name``, ``whose``: how the error names the value; a LeRobot import's is a
    FEATURE.)"""
    known = (*schema.OBS_IMAGE_KEYS, *schema.OBS_LOWDIM_KEYS)
    out: dict[str, str] = {}
    for item in pairs or ():
        key, sep, value = str(item).partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key or not value:
            raise BadInput(f"--map {item!r}: expected KEY={value_name} (a craft obs key = "
                           f"{whose})")
        if key not in known:
            raise BadInput(f"--map {item!r}: {key!r} is no craft obs key; known: "
                           f"{', '.join(known)}")
        if key in out and out[key] != value:
            raise BadInput(f"--map maps {key} twice ({out[key]!r}, {value!r})")
        out[key] = value
    return out



def inspect(path: Path, obs_map: dict[str, str], rate_hz: float | None = None,
            instruction: str | None = None) -> Source:
    """Check a robomimic file's structure against what craft needs; BadInput (one line)
    naming the file, the demo and the key otherwise. Reads shapes and attrs, no data."""
    path = Path(path)
    f = open_hdf5(path)
    try:
        with f:
            return _inspect(path, f, obs_map, rate_hz, instruction)
    except OSError as e:
        raise BadInput(f"{path}: unreadable, truncated or corrupt ({one_line(e)})") from None


def _inspect(path: Path, f: h5py.File, obs_map: dict[str, str], rate_hz: float | None,
             instruction: str | None) -> Source:
    def fail(msg: str) -> BadInput:
        return BadInput(f"{path}: {msg}")

    if schema.DATA not in f or not isinstance(f[schema.DATA], h5py.Group):
        raise fail(f"missing group '/{schema.DATA}' (robomimic's layout: "
                   "/data/demo_<i>/{actions, obs/<key>})")
    data = f[schema.DATA]
    env_args: dict[str, Any] = {}
    if "env_args" in data.attrs:
        try:
            parsed = json.loads(attr_text(data.attrs["env_args"]))
        except ValueError:
            parsed = None
        env_args = parsed if isinstance(parsed, dict) else {}
    demos = tuple(sorted(data.keys(), key=demo_sort_key))
    if not demos:
        raise fail(f"no demos under /{schema.DATA}")

    first = data[demos[0]]
    keys, missing = _resolve_keys(first, demos[0], obs_map, fail)
    has_timestamps = True
    for name in demos:
        g = data[name]
        if not isinstance(g, h5py.Group):
            raise fail(f"/{schema.DATA}/{name} is not a group")
        n = _check_demo(g, name, keys, fail)
        for craft_key in missing:  # every demo lacks the same streams
            own = obs_map.get(craft_key, craft_key)
            if f"{schema.OBS}/{own}" in g:
                raise fail(f"{name} holds obs '{own}' ({craft_key}), which {demos[0]} lacks")
        has_timestamps &= _check_timestamps(g, name, n, fail)
        if instruction is None and "instruction" not in g.attrs:
            raise fail(f"{name} carries no instruction; pass --instruction TEXT (the "
                       "policy's language encoder needs one)")
        for a in ("instruction", "operator"):  # text, or refused here (not in the dataset)
            if a in g.attrs and (a != "instruction" or instruction is None):
                attr_string(g, a, name, fail)
    rate = _rate(env_args, rate_hz, fail)
    unused = tuple(sorted(set(first[schema.OBS].keys()) - set(keys.values())))
    return Source(path=path, env_args=env_args, keys=keys, missing=missing, demos=demos,
                  splits=_splits(f, demos, fail), rate_hz=rate, has_timestamps=has_timestamps,
                  unused=unused)


def _resolve_keys(g: h5py.Group, name: str, obs_map: dict[str, str], fail: Any
                  ) -> tuple[dict[str, str], tuple[str, ...]]:
    """(craft key -> file key for the streams the file has, the optional ones it lacks)."""
    if schema.OBS not in g or not isinstance(g[schema.OBS], h5py.Group):
        raise fail(f"{name}: missing group '{schema.OBS}'")
    obs = g[schema.OBS]
    have = ", ".join(sorted(obs.keys())) or "none"
    keys: dict[str, str] = {}
    missing = []
    for craft_key in (*schema.OBS_IMAGE_KEYS, *schema.OBS_LOWDIM_KEYS):
        own = obs_map.get(craft_key, craft_key)
        if own in obs:
            keys[craft_key] = own
        elif craft_key in obs_map:
            raise fail(f"--map {craft_key}={own}: {name} has no obs '{own}' (obs keys: {have})")
        elif craft_key in schema.OPTIONAL_STREAMS:
            missing.append(craft_key)
        else:
            raise fail(f"{name} has no obs '{craft_key}', which craft needs (obs keys: {have}); "
                       f"name the file's key with --map {craft_key}=KEY")
    if not any(k in keys for k in schema.OBS_IMAGE_KEYS):
        raise fail(f"{name} has no camera under craft's names {', '.join(schema.OBS_IMAGE_KEYS)} "
                   f"(obs keys: {have}); name one with --map agentview_image=KEY")
    return keys, schema.check_missing(tuple(missing))


def _check_demo(g: h5py.Group, name: str, keys: dict[str, str], fail: Any) -> int:
    """The demo's sample count; BadInput on a missing or mis-shaped actions or obs key."""
    if schema.ACTIONS not in g or not isinstance(g[schema.ACTIONS], h5py.Dataset):
        raise fail(f"{name}: missing key '{schema.ACTIONS}'")
    actions = g[schema.ACTIONS]
    if actions.ndim != 2 or actions.shape[0] < 1:
        raise fail(f"{name}: '{schema.ACTIONS}' has shape {actions.shape}, expected (T, "
                   f"{schema.ACTION_DIM})")
    n = actions.shape[0]
    if actions.dtype.kind not in "fiu":
        raise fail(f"{name}: '{schema.ACTIONS}' holds {actions.dtype}, expected numbers (a "
                   "value written as text would be re-read from its digits)")
    if actions.shape[1] != schema.ACTION_DIM:
        raise fail(f"{name}: actions are {actions.shape[1]} wide; craft's policies take "
                   f"{schema.ACTION_DIM} (7 joint position targets [rad] + the gripper command)")
    if "num_samples" in g.attrs and int(g.attrs["num_samples"]) != n:
        raise fail(f"{name}: attr num_samples = {int(g.attrs['num_samples'])}, actions hold {n}")
    for craft_key, own in keys.items():
        key = f"{schema.OBS}/{own}"
        if key not in g or not isinstance(g[key], h5py.Dataset):
            raise fail(f"{name}: missing key '{key}' ({craft_key})")
        ds = g[key]
        if craft_key in schema.OBS_IMAGE_KEYS:
            if ds.dtype != np.uint8 or ds.ndim != 4 or ds.shape[3] != 3 or ds.shape[0] != n \
                    or min(ds.shape[1:3]) < 1:
                raise fail(f"{name}: '{key}' ({craft_key}) is {ds.dtype} {ds.shape}, expected "
                           f"uint8 ({n}, H, W, 3) with H, W >= 1")
        else:
            dim = schema.OBS_LOWDIM_KEYS[craft_key]
            if ds.shape != (n, dim) or ds.dtype.kind not in "fiu":
                raise fail(f"{name}: '{key}' ({craft_key}) is {ds.dtype} {ds.shape}, expected "
                           f"numbers ({n}, {dim})")
    for key in (schema.REWARDS, schema.DONES):
        if key in g and g[key].shape not in ((n,), (n, 1)):
            raise fail(f"{name}: '{key}' has shape {g[key].shape}, expected ({n},)")
    return n


def attr_string(g: h5py.Group, attr: str, name: str, fail: Any) -> str:
    """A demo's text attr (its instruction, its operator) as a str; BadInput for bytes that
    are not UTF-8 (their repr would become the policy's instruction) or a value that is not
    text (a number, an array)."""
    fix = "; pass --instruction TEXT" if attr == "instruction" else ""
    try:
        value = g.attrs[attr]
    except UnicodeDecodeError as e:  # h5py decodes a UTF-8 string attr as it reads it
        raise fail(f"{name}: its {attr} is not UTF-8 text ({one_line(e)}){fix}") from None
    if isinstance(value, np.ndarray) and value.shape in ((), (1,)):
        value = value.reshape(-1)[0]
    if isinstance(value, bytes):
        try:
            return value.decode("utf-8")
        except UnicodeDecodeError as e:
            raise fail(f"{name}: its {attr} is not UTF-8 text (byte {e.start}: "
                       f"{value[e.start:e.start + 1]!r}){fix}") from None
    if isinstance(value, str):
        return value
    raise fail(f"{name}: its {attr} is {type(value).__name__}, not text{fix}")


def _check_timestamps(g: h5py.Group, name: str, n: int, fail: Any) -> bool:
    """Whether the demo holds timestamps (checked: [T], strictly increasing)."""
    if schema.TIMESTAMPS not in g:
        return False
    t = np.asarray(g[schema.TIMESTAMPS][()], np.float64).reshape(-1)
    if len(t) != n or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        raise fail(f"{name}: '{schema.TIMESTAMPS}' must be {n} strictly increasing times")
    return True


def _rate(env_args: dict[str, Any], asked: float | None, fail: Any) -> float:
    """The policy rate [Hz]: ``asked`` (--rate), else the file's env_args (craft's ``rate_hz``,
    robosuite's ``env_kwargs.control_freq``)."""
    if asked is not None:
        return float(asked)
    kwargs = env_args.get("env_kwargs")
    for value in (env_args.get("rate_hz"),
                  kwargs.get("control_freq") if isinstance(kwargs, dict) else None):
        if value is None:
            continue
        if not isinstance(value, (int, float)) or isinstance(value, bool) or \
                not schema.MIN_RATE_HZ <= value <= schema.MAX_RATE_HZ:
            raise fail(f"env_args' rate {value!r} is not a rate in [{schema.MIN_RATE_HZ}, "
                       f"{schema.MAX_RATE_HZ}] Hz; "
                       "pass --rate HZ (the rate the actions were sent at)")
        return float(value)
    raise fail("no policy rate: its env_args give none (rate_hz, env_kwargs.control_freq); "
               "pass --rate HZ (the rate the actions were sent at)")


def _splits(f: h5py.File, demos: tuple[str, ...], fail: Any) -> dict[str, str]:
    """demo -> split from the file's /mask/train and /mask/valid ({} when it has no train)."""
    if f"{schema.MASK}/{schema.TRAIN}" not in f:
        return {}
    out: dict[str, str] = {}
    for split in (schema.TRAIN, schema.VALID):
        key = f"{schema.MASK}/{split}"
        if key not in f:
            continue
        names = [attr_text(s) for s in np.asarray(f[key][()]).reshape(-1)]
        unknown = [s for s in names if s not in demos]
        if unknown:
            raise fail(f"/{key} names demos that do not exist: {unknown[:5]}")
        both = [s for s in names if s in out]
        if both:
            raise fail(f"/{schema.MASK}/{schema.TRAIN} and /{key} both hold {both[:5]}")
        out.update(dict.fromkeys(names, split))
    if schema.TRAIN not in out.values():
        raise fail(f"/{schema.MASK}/{schema.TRAIN} is empty (training needs at least one demo)")
    return out


@dataclass(frozen=True)
class Demo:
    """One imported demo, as :class:`stages.data.writer.DatasetWriter` takes it."""

    obs: dict[str, np.ndarray]  # craft obs key -> [T, ...] (images resized)
    actions: np.ndarray  # float32 [T, 8], exactly the file's
    times: np.ndarray  # float64 [T] [s] since the demo's start
    rewards: np.ndarray | None  # the file's, if it has them
    dones: np.ndarray | None
    attrs: dict[str, Any]  # the demo's own instruction, success, seed, operator, if any


def read_demo(f: h5py.File, source: Source, name: str, image_size: int) -> Demo:
    """Read demo ``name`` of an inspected file: mapped obs keys under craft's names, low-dim
    values exactly (as float32), images area-resized to ``image_size`` (as convert resizes)."""
    g = f[f"{schema.DATA}/{name}"]
    actions = np.asarray(g[schema.ACTIONS][()], np.float32)
    n = len(actions)
    obs: dict[str, np.ndarray] = {}
    for craft_key, own in source.keys.items():
        x = g[f"{schema.OBS}/{own}"][()]
        obs[craft_key] = (resize_images(x, image_size) if craft_key in schema.OBS_IMAGE_KEYS
                          else np.asarray(x, np.float32))
    if source.has_timestamps:
        t = np.asarray(g[schema.TIMESTAMPS][()], np.float64).reshape(-1)
        times = t - t[0]
    else:
        times = np.arange(n, dtype=np.float64) / source.rate_hz
    rewards = (np.asarray(g[schema.REWARDS][()], np.float32).reshape(-1)
               if schema.REWARDS in g else None)
    dones = np.asarray(g[schema.DONES][()]).reshape(-1).astype(np.uint8) \
        if schema.DONES in g else None
    attrs = read_attrs(f, name)
    return Demo(obs, actions, times, rewards, dones, attrs)


def read_attrs(f: h5py.File, name: str) -> dict[str, Any]:
    """The craft demo attrs that demo ``name`` carries itself (instruction, operator, success,
    an integer seed); robomimic files usually carry none."""
    g = f[f"{schema.DATA}/{name}"]
    attrs: dict[str, Any] = {}
    for a in ("instruction", "operator"):
        if a in g.attrs:
            attrs[a] = attr_string(g, a, name, lambda msg: BadInput(f"{f.filename}: {msg}"))
    if "success" in g.attrs:
        attrs["success"] = bool(g.attrs["success"])
    if "seed" in g.attrs and np.issubdtype(np.asarray(g.attrs["seed"]).dtype, np.integer):
        attrs["seed"] = int(g.attrs["seed"])
    return attrs


def camera_size(f: h5py.File, source: Source) -> int | None:
    """The side of the file's square camera frames [px] (None when not square or they differ)."""
    sides = set()
    for name in source.demos:
        for craft_key, own in source.keys.items():
            if craft_key in schema.OBS_IMAGE_KEYS:
                _, h, w, _ = f[f"{schema.DATA}/{name}/{schema.OBS}/{own}"].shape
                sides.add((h, w))
    (h, w), = sides if len(sides) == 1 else [(None, None)]
    return int(h) if h is not None and h == w else None
