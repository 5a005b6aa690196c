"""Python entry points for a loop of your own, resolving artifacts as the command line does.

    from craft_cli.api import load_policy
    policy = load_policy("3fa8c2")          # a train artifact's key prefix, as `craft cache ls`
    policy = load_policy(".craft/train/3fa8c2d1e0b4a977")   # or its directory
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

from craft_cli.cache.artifacts import DEFAULT_CACHE_DIR, resolve_artifact
from craft_cli.cache.store import Cache

if TYPE_CHECKING:
    from stages.policy.checkpoint import Policy


def cache_root(cache_dir: str | Path | None = None) -> Path:
    """``cache_dir``, else ``$CRAFT_CACHE_DIR``, else ``.craft`` (the CLI's ``--cache-dir``)."""
    if cache_dir is not None:
        return Path(cache_dir)
    return Path(os.environ.get("CRAFT_CACHE_DIR") or DEFAULT_CACHE_DIR)


def load_policy(ref: str | Path, cache_dir: str | Path | None = None) -> Policy:
    """The trained policy of a train artifact: its directory, a path relative to the cache, or
    a key prefix; BadInput naming the cache when it is none of these or not a train artifact."""
    from stages.policy.checkpoint import load_policy as load

    return load(resolve_artifact(Cache(cache_root(cache_dir)), str(ref), "train", "policy"))
