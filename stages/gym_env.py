"""The five tasks as gymnasium environments: ``craft/UsbInsertion-v0``, ``craft/ShaftInHole-v0``,
``craft/FlipCarton-v0``, ``craft/WipeWhiteboard-v0``, ``craft/RollPlasticine-v0``.

Importing this module registers them (gymnasium 1.x loads no plugins by itself)::

    import gymnasium, stages.gym_env
    env = gymnasium.make("craft/ShaftInHole-v0", variant="nominal", render_mode="rgb_array")

or in one call, ``gymnasium.make("stages.gym_env:craft/ShaftInHole-v0")``. One ``step(action)``
is one policy period of :meth:`stages.sim.env.Env.step`, the call the executor of ``craft
eval`` makes per tick (:func:`stages.sim.rollout.rollout`), and an episode ends where an eval
trial does: ``terminated`` when the task's own success check holds after a step (reward 1.0,
else 0.0), ``truncated`` when the time limit is reached without it (:func:`~stages.sim.rollout.
time_up`; the task's limit, or ``max_duration_s``). The action is a_k of the action contract
(:mod:`stages.sim.command`): 7 joint targets [rad] and the finger opening [m], float32, executed
as given (not clipped to the space, as eval does not clip). Observations are the
:class:`~stages.sim.env.Env`'s, under the dataset's key names, plus ``instruction``.

Scenes: ``reset(seed=s)`` is eval trial ``s`` (the evaluation seed stream of
:mod:`stages.common.seeds`); ``reset()`` continues with ``s + 1, s + 2, ...``, from ``craft
eval``'s first seed (1000) before any seed is given; ``options={"split": "train"}`` draws from
the collection stream instead (a demonstration's scene, from seed 0). ``info``: ``seed``,
``split``, ``success``, ``command`` (the last command sent (8,), float64: a relative policy's
anchor), and the task's metrics (``time_s`` [s], ``peak_force_n`` [N], ...).
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
except ImportError as e:  # the optional extra
    raise ImportError(f"stages.gym_env needs gymnasium ({e}): pip install -e '.[gym]'") from e

from stages.common.errors import BadInput, UnknownName
from stages.common.settings import check_seed
from stages.data import schema
from stages.data.schema import env_id
from stages.evaluate import FIRST_SEED, SPLITS, STREAM
from stages.sim import scene
from stages.sim.clocks import CAMERA_SIZE_PX, POLICY_RATE_HZ
from stages.sim.env import Env
from stages.sim.robot import ARM_JOINTS
from stages.sim.rollout import time_up
from stages.tasks import TASKS, check_variant, get_task

RENDER_MODES = ("rgb_array",)
INSTRUCTION_CHARS = 256  # the Text space's longest instruction
PRIVILEGED = "privileged_object_pose"  # in the observation only with privileged=True


class CraftEnv(gymnasium.Env):
    """One task's world, stepped once a policy tick.

    task: a name of :data:`stages.tasks.TASKS`; variant: the scene variant; camera_size: both
    cameras' side [px]; rate_hz: the policy rate [Hz] (a trained policy's ``meta["rate_hz"]``);
    max_duration_s: an episode's time limit [s], 0: the task's; privileged: also observe the
    task object's pose in the tcp frame (``privileged_object_pose``, for the ``privileged``
    policy variant). ``sim`` is the underlying :class:`~stages.sim.env.Env`.
    """

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES),  # noqa: RUF012 (gymnasium's)
                                "render_fps": POLICY_RATE_HZ}

    def __init__(self, task: str, variant: str = "nominal", camera_size: int = CAMERA_SIZE_PX,
                 render_mode: str | None = None, rate_hz: float = POLICY_RATE_HZ,
                 max_duration_s: float = 0.0, privileged: bool = False, **unknown: Any):
        if unknown:  # named with what exists (a TypeError would not say)
            known = [a for a in inspect.signature(CraftEnv).parameters
                     if a not in ("task", "unknown")]
            raise UnknownName(f"argument of {env_id(task)}", min(unknown), known)
        spec = get_task(task)
        check_variant(spec, variant)
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise UnknownName("render mode", render_mode, RENDER_MODES)
        if isinstance(camera_size, bool) or not isinstance(camera_size, int | np.integer) \
                or camera_size < 1:
            raise BadInput(f"camera_size must be a positive number of pixels, got {camera_size!r}")
        if not max_duration_s >= 0:
            raise BadInput(f"max_duration_s must be >= 0 (0: the task's), got {max_duration_s!r}")
        self.sim = Env(spec, variant, int(camera_size), rate_hz=float(rate_hz))
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.sim.rate_hz}
        self.limit_s = float(max_duration_s) or spec.max_duration_s
        self.privileged = bool(privileged)
        model = self.sim.model
        arm = [model.joint(scene.ROBOT_PREFIX + name).id for name in ARM_JOINTS]
        finger = model.actuator_ctrlrange[self.sim.follower.gripper_idx]
        low, high = (np.r_[model.jnt_range[arm, i], finger[i]].astype(np.float32)
                     for i in (0, 1))
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        image = spaces.Box(0, 255, (camera_size, camera_size, 3), dtype=np.uint8)
        lowdim = {k: spaces.Box(-np.inf, np.inf, (n,), dtype=np.float32)
                  for k, n in schema.OBS_LOWDIM_KEYS.items() if k != PRIVILEGED or privileged}
        observed: dict[str, spaces.Space] = {
            **{k: image for k in schema.OBS_IMAGE_KEYS}, **lowdim,
            "instruction": spaces.Text(INSTRUCTION_CHARS, charset=_instruction_charset())}
        observation_space = spaces.Dict(observed)
        self.observation_space = observation_space
        self._observation_keys = tuple(observation_space.spaces)  # its order
        self._next_seed = dict(FIRST_SEED)  # per split: the scene of a reset without a seed
        self._episode: tuple[str, int] | None = None  # (split, seed) since the last reset
        self._frame: np.ndarray | None = None  # the scene camera's latest frame
        self._closed = False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Scene ``seed`` of the split (default: the next one); ``options``: ``{"split":
        "eval" | "valid" | "train"}``."""
        super().reset(seed=seed)
        options = dict(options or {})
        split = options.pop("split", "eval")
        if options:
            raise UnknownName("reset option", min(options), ("split",))
        if split not in SPLITS:
            raise UnknownName("split", split, SPLITS)
        scene_seed = self._next_seed[split] if seed is None else int(seed)
        check_seed("seed", scene_seed)
        self._next_seed[split] = scene_seed + 1
        self._episode = (split, scene_seed)
        return (self._observation(self.sim.reset(scene_seed, split=STREAM[split])),
                self._info())

    def step(self, action) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """Send ``action`` (8,) and run one policy period."""
        if self._episode is None:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        action = np.asarray(action)
        if action.shape != self.action_space.shape:
            raise BadInput(f"an action is (q_d (7) [rad], finger (1) [m]), shape (8,); got "
                           f"shape {action.shape}")
        obs = self._observation(self.sim.step(action))
        success = self.sim.success()
        truncated = not success and time_up(self.sim, self.limit_s)
        return obs, 1.0 if success else 0.0, success, truncated, self._info(success)

    def render(self) -> np.ndarray | None:
        """``rgb_array``: the scene camera's (``agentview``) latest frame, uint8 (S, S, 3), the
        one in the last observation; None without a render mode."""
        if self.render_mode is None:
            return None
        if self._frame is None:
            raise gymnasium.error.ResetNeeded("call reset() before render()")
        return self._frame.copy()

    def close(self) -> None:
        """Close the renderer (again: nothing)."""
        if not self._closed:
            self.sim.close()
            self._closed = True

    def _observation(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        keys = self._observation_keys  # copies below: the env reuses its frames
        out: dict[str, Any] = {k: np.array(obs[k]) for k in keys if k != "instruction"}
        out["instruction"] = self.sim.instruction
        self._frame = obs[schema.OBS_IMAGE_KEYS[0]]  # the env's own: a new array each frame
        return out

    def _info(self, success: bool | None = None) -> dict[str, Any]:
        assert self._episode is not None  # after a reset
        split, seed = self._episode
        success = self.sim.success() if success is None else success
        return {"seed": seed, "split": split, "success": bool(success),
                "command": self.sim.command.copy(),
                **{k: float(v) for k, v in self.sim.metrics().items()}}


def _instruction_charset() -> frozenset[str]:
    """Letters, digits, punctuation, the space, and every character of the tasks'
    instructions."""
    import string

    return frozenset(string.ascii_letters + string.digits + string.punctuation + " "
                     + "".join(task.instruction for task in TASKS.values()))


def register_envs() -> list[str]:
    """Register every task's id with gymnasium (an id already registered is left as it is);
    the ids, in the registry's order."""
    ids = []
    for name in TASKS:
        ids.append(env_id(name))
        if ids[-1] not in gymnasium.registry:
            gymnasium.register(id=ids[-1], entry_point=f"{__name__}:CraftEnv",
                               kwargs={"task": name})
    return ids


ENV_IDS = register_envs()
