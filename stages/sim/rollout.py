"""The executor: a closed-loop rollout of any chunk planner under the action contract.

``craft eval`` (a trained policy) and :mod:`stages.evaluate.oracles` (the demonstrations' own chunks,
a nearest-neighbour imitator) run the same loop, so an oracle that succeeds shows that labels,
chunking and execution agree, and a policy that fails does so on its own account::

    o_0 = env.reset(seed)
    every re-plan (k = 0, action_steps, 2·action_steps, ...):
        chunk = plan(k, o_k, last command)      # absolute commands a_k .. a_{k+H-1}
        send chunk[0 .. action_steps-1], one a policy tick   (Env.step)
    with temporal ensembling (m > 0): re-plan every tick; send the exp(-m·i)-weighted mean of
    every live chunk's entry for this tick (ACT).

The rollout ends at the task's success (checked after every tick, when asked) or at the time
limit (:func:`time_up`); ``stages.gym_env`` steps the same ticks one ``Env.step`` at a time and
ends its episodes by the same two checks.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from stages.common.chunks import ChunkQueue, ensemble_action

__all__ = ["Planner", "Rollout", "ensemble_action", "rollout", "time_up"]

# (tick k, observation o_k, the last command sent (8,)) -> absolute chunk (H, 8) of a_k, ...
# (its first action_steps rows suffice without temporal ensembling: only they are executed)
Planner = Callable[[int, dict, np.ndarray], np.ndarray]


@dataclass
class Rollout:
    """What one rollout did: outcome, the per-tick trace, the commands sent, video frames."""

    success: bool
    time_s: float
    time_to_success_s: float | None
    trace: dict[str, np.ndarray]  # t (K,), tau, tau_ext, q (K, 7): the observation after tick k
    commands: np.ndarray  # (K, 8) a_0 .. a_{K-1}
    frames: list[np.ndarray] = field(default_factory=list)


def time_up(env, limit_s: float) -> bool:
    """Whether ``env``'s time since the reset has reached ``limit_s`` [s] (a trial's end)."""
    return env.time_s >= limit_s - 1e-9


def rollout(env, plan: Planner, seed: int, split: str = "eval", *, action_steps: int = 8,
            temporal_ensemble: float = 0.0, limit_s: float = 0.0, stop_on_success: bool = True,
            video: bool = False,
            observe: Callable[[dict, np.ndarray], None] | None = None) -> Rollout:
    """Reset ``env`` to scene ``seed`` of ``split`` and execute ``plan`` until success (when
    ``stop_on_success``) or ``limit_s`` (0 = the task's limit). ``observe(obs, last_command)``,
    if given, sees every tick's observation after that tick's plan (a policy's history)."""
    obs = env.reset(seed, split=split)
    limit_s = limit_s or env.task.max_duration_s
    trace: dict[str, list] = {"t": [], "tau": [], "tau_ext": [], "q": []}
    commands: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    queue = ChunkQueue(action_steps, temporal_ensemble)  # its tick is k
    time_to_success = None
    while not time_up(env, limit_s) and time_to_success is None:
        if queue.due():
            queue.add(plan(queue.tick, obs, env.command.copy()))
        if observe is not None:
            observe(obs, env.command.copy())
        action = queue.pop()
        # the images are looked at only where a chunk is predicted next, a history is kept or
        # the trial is filmed: the frames between re-plans are not rendered (Env.step's look)
        obs = env.step(action, look=video or observe is not None or queue.due())
        commands.append(np.asarray(action, dtype=np.float64))
        trace["t"].append(env.time_s)
        trace["tau"].append(obs["robot0_joint_torque"])
        trace["tau_ext"].append(obs["robot0_tau_ext"])
        trace["q"].append(obs["robot0_joint_pos"])
        if video and "agentview_image" in obs:
            frames.append(np.concatenate([obs["agentview_image"],
                                          obs["robot0_eye_in_hand_image"]], axis=1))
        if stop_on_success and env.success():
            time_to_success = env.time_s
    success = time_to_success is not None if stop_on_success else env.success()
    return Rollout(success=bool(success), time_s=env.time_s, time_to_success_s=time_to_success,
                   trace={k_: np.asarray(v, dtype=np.float32) for k_, v in trace.items()},
                   commands=np.asarray(commands).reshape(-1, 8), frames=frames)
