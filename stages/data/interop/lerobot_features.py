"""Which feature of a LeRobot directory holds each craft obs key: the exporter's mapping
(``lerobot_format.FEATURES``, the fingers a part of ``observation.state``), a feature of the key's
own name, or ``--map KEY=FEATURE``; the shapes a feature must have. Used by
:mod:`stages.data.interop.lerobot_import`."""

from __future__ import annotations

from typing import Any

from stages.data import schema
from stages.data.interop import lerobot_format

# craft obs key -> its feature in a craft export: the default mapping
DEFAULT_FEATURES: dict[str, str] = {**lerobot_format.CAMERAS,
                                    **{k: v[0] for k, v in lerobot_format.FEATURES.items()}}
VISUAL = ("video", "image")


def names_of_features(features: dict[str, Any]) -> str:
    return ", ".join(features) or "none"


def shape_of(ft: Any) -> tuple[int, ...]:
    shape = ft.get("shape") if isinstance(ft, dict) else None
    try:
        return tuple(int(s) for s in shape) if shape is not None else ()
    except (TypeError, ValueError):
        return ()


def width_of(shape: tuple[int, ...]) -> str:
    return str(shape[0]) if len(shape) == 1 else "x".join(map(str, shape)) or "?"


def _start(craft_key: str, feature: str, ft: dict[str, Any], whole: bool) -> int | None:
    """Where ``craft_key``'s values start in the feature ``ft`` (None: it does not hold them).
    ``whole`` (a feature named by --map, or by craft's own key): the feature is the key's, as
    wide. Else the key may be a part of a shared feature (``lerobot_format.FEATURES``: the
    fingers in observation.state), found by the feature's names, or by its width: the whole
    shared layout, or the first part alone (a state without the fingers)."""
    shape, dim = shape_of(ft), schema.OBS_LOWDIM_KEYS[craft_key]
    if len(shape) != 1:
        return None
    if whole:
        return 0 if shape[0] == dim else None
    own = lerobot_format.FEATURES[craft_key][1]
    names = ft.get("names")
    if isinstance(names, list) and len(names) == shape[0] and all(isinstance(n, str)
                                                                   for n in names):
        hits = [i for i in range(len(names) - dim + 1) if tuple(names[i:i + dim]) == own]
        if hits:
            return hits[0]
    parts = lerobot_format.layout(lerobot_format.FEATURES).get(feature, ())
    full = lerobot_format.names_of(parts)
    start = full.index(own[0]) if parts and own and own[0] in full else 0
    if shape[0] == len(full):
        return start
    return 0 if shape[0] == dim and start == 0 else None


def resolve(features: dict[str, Any], obs_map: dict[str, str], fail: Any
             ) -> tuple[dict[str, str], dict[str, int], tuple[str, ...], int | None]:
    """(craft key -> feature for the streams the dataset has, a low-dim key -> where its
    values start in that feature, the optional ones it lacks, the side of its square
    frames)."""
    keys: dict[str, str] = {}
    offsets: dict[str, int] = {}
    missing = []
    sides: set[tuple[int, int]] = set()
    for craft_key in (*schema.OBS_IMAGE_KEYS, *schema.OBS_LOWDIM_KEYS):
        feature = obs_map.get(craft_key, DEFAULT_FEATURES[craft_key])
        if craft_key not in obs_map and feature not in features and craft_key in features:
            feature = craft_key  # a dataset that kept robomimic's names (and --map KEY=KEY)
        ft = features.get(feature)
        if ft is None:
            if craft_key in obs_map:
                raise fail(f"--map {craft_key}={feature}: no feature '{feature}' (features: "
                           f"{names_of_features(features)})")
            if craft_key not in schema.OPTIONAL_STREAMS:
                raise fail(f"no feature '{feature}' ({craft_key}), which craft needs "
                           f"(features: {names_of_features(features)}); name the dataset's with --map "
                           f"{craft_key}=FEATURE")
            missing.append(craft_key)
            continue
        dtype, shape = ft.get("dtype"), shape_of(ft)
        if craft_key in schema.OBS_IMAGE_KEYS:
            names = ft.get("names") if isinstance(ft.get("names"), list) else []
            channels = names.index("channels") if "channels" in names else len(shape) - 1
            if dtype not in VISUAL or len(shape) != 3 or shape[channels] != 3:
                raise fail(f"feature '{feature}' ({craft_key}) is {dtype} {list(shape)}, "
                           "expected a video or image of shape [H, W, 3]")
            sides.add(tuple(s for i, s in enumerate(shape) if i != channels))  # type: ignore[arg-type]
        else:
            dim = schema.OBS_LOWDIM_KEYS[craft_key]
            whole = craft_key in obs_map or feature == craft_key
            start = None if dtype in (*VISUAL, "string") else _start(craft_key, feature, ft,
                                                                       whole)
            legacy = lerobot_format.LEGACY_FEATURES.get(craft_key)
            if (start is None and not whole and legacy in features
                    and features[legacy].get("dtype") not in (*VISUAL, "string")
                    and _start(craft_key, legacy, features[legacy], True) == 0):
                feature, start = legacy, 0  # an export from before it joined the state
            if start is None:
                shared = len(lerobot_format.layout(lerobot_format.FEATURES).get(feature, ())) > 1
                if shared and not whole and craft_key in schema.OPTIONAL_STREAMS:
                    missing.append(craft_key)  # e.g. a state of the arm's joints alone
                    continue
                raise fail(f"feature '{feature}' ({craft_key}) is {dtype} {list(shape)}, "
                           f"expected numbers [{dim}] (craft's {craft_key} is {dim} wide)")
            offsets[craft_key] = start
        keys[craft_key] = feature
    if not any(k in keys for k in schema.OBS_IMAGE_KEYS):
        defaults = " nor ".join(repr(DEFAULT_FEATURES[k]) for k in schema.OBS_IMAGE_KEYS)
        raise fail(f"no camera: neither feature {defaults} (features: {names_of_features(features)}); "
                   "name one with --map agentview_image=FEATURE")
    (h, w), = sides if len(sides) == 1 else [(None, None)]
    return keys, offsets, schema.check_missing(tuple(missing)), (
        int(h) if h is not None and h == w else None)
