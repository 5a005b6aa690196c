"""A person at the leader: the input layer of interactive teleoperation.

Key events go in, an :class:`~stages.sim.teleop.Operator` comes out. A :class:`KeySource` says
which keys were pressed by an operator tick; :class:`HumanOperator` turns them, at the operator
rate, into the intent the scripted operators give (a tcp pose for the leader and a finger
opening), which :func:`stages.sim.teleop.run_episode` maps through the same IK, leader, impedance
follower and force feedback. In use the MuJoCo viewer's key callback fills a :class:`KeyQueue`
(from the viewer's thread); in tests a :class:`KeyScript` replays timestamped keys, headless and
as fast as the simulation runs. Every key an episode used is logged with the simulated instant
it acted at, so a log replayed by a :class:`KeyScript` gives the same episode.

Each press moves the tcp *target* one step (the viewer reports presses, not holds); the
commanded pose follows the target at a bounded speed, so the leader is led like a hand would
lead it, not teleported. Keys are named as in :data:`KEYMAP` (robosuite's keyboard layout for
the motions, lerobot-record's for the episode control).
"""

from __future__ import annotations

import json
import queue
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from stages.common.errors import BadInput
from stages.sim.clocks import OPERATOR_RATE_HZ
from stages.sim.kinematics import rot_y, rot_z, slerp
from stages.sim.teleop import OperatorCommand, OperatorView

# GLFW key codes (what the viewer's key callback gets) -> key names
GLFW_KEYS = {**{ord(c): c.lower() for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ"},
             32: "space", 45: "minus", 61: "equal", 256: "escape", 259: "backspace",
             262: "right", 263: "left"}
KEY_NAMES = frozenset(GLFW_KEYS.values())

# translation keys -> world direction; rotation keys -> (world axis, sign)
MOVES = {"w": (1.0, 0.0, 0.0), "s": (-1.0, 0.0, 0.0), "a": (0.0, 1.0, 0.0),
         "d": (0.0, -1.0, 0.0), "r": (0.0, 0.0, 1.0), "f": (0.0, 0.0, -1.0)}
TURNS = {"z": (0, 1.0), "x": (0, -1.0), "t": (1, 1.0), "g": (1, -1.0), "c": (2, 1.0),
         "v": (2, -1.0)}
# backspace is the viewer's own reset of the simulation (it zeroes the follower's state at the
# next sync): the episode it hit is discarded
CONTROL = {"right": "end", "left": "discard", "backspace": "discard", "escape": "quit"}
KEYMAP = {  # key -> what it does (the README's table and the viewer's help text)
    "w / s": "tcp target +x / -x (away from / towards the robot's base)",
    "a / d": "tcp target +y / -y (left / right, seen from behind the robot)",
    "r / f": "tcp target up / down",
    "z / x": "roll: turn about world x, + / -",
    "t / g": "pitch: turn about world y, + / -",
    "c / v": "yaw: turn about world z, + / -",
    "space": "gripper: open / back to the task's grip",
    "= / -": "step size up / down",
    "right": "end the episode: keep it (success is the task's check)",
    "left": "discard the episode and record that scene again",
    "backspace": "(the viewer's reset of the simulation) discards the episode too",
    "escape": "quit: keep the episodes kept so far, drop the one in progress",
}
STEPS_M = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02)  # [m] the step a press moves the target
TURN_PER_M = np.deg2rad(1.0) / 0.002  # [rad/m] a step turns 1 deg per 2 mm of its length
DEFAULT_STEP = 3  # 5 mm
SPEED_MPS = 0.08  # [m/s] the commanded tcp follows the target at most this fast
TURN_RAD_S = np.deg2rad(60.0)  # [rad/s] and turns at most this fast
FINGER_OPEN_M = 0.04  # [m] per finger: the Panda hand open
WORKSPACE_M = ((0.2, 0.8), (-0.4, 0.4), (0.0, 0.6))  # [m] the target stays in this box
DT_S = 1.0 / OPERATOR_RATE_HZ


class KeySource(Protocol):
    """The keys of one episode attempt."""

    def poll(self, time_s: float) -> list[str]:
        """The names of the keys pressed since the last poll, up to ``time_s`` [s] into the
        attempt."""


class KeyQueue:
    """Keys pressed in the viewer: its key callback pushes GLFW codes (:meth:`push`, from the
    viewer's thread); each operator tick takes what arrived (:meth:`poll`). One queue serves
    every attempt of a session (:meth:`attempt` empties it)."""

    def __init__(self) -> None:
        self._queue: queue.SimpleQueue[str] = queue.SimpleQueue()

    def push(self, code: int) -> None:
        """The viewer's ``key_callback``: a key code; keys without a name are ignored."""
        name = GLFW_KEYS.get(int(code))
        if name is not None:
            self._queue.put(name)

    def poll(self, time_s: float = 0.0) -> list[str]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def attempt(self, index: int) -> KeyQueue:
        """The source of attempt ``index``: this queue, emptied of the keys pressed before it but
        a backspace (the viewer's reset reaches the simulation at its next sync: the attempt it
        would start with is discarded)."""
        if "backspace" in self.poll():
            self._queue.put("backspace")
        return self


@dataclass
class ScriptedKeys:
    """Timestamped keys of one attempt, ``[(time_s, name), ...]``, each given out at the first
    poll at or after its time."""

    events: list[tuple[float, str]]
    _next: int = 0

    def __post_init__(self) -> None:
        self.events = sorted(((float(t), str(k)) for t, k in self.events), key=lambda e: e[0])
        unknown = sorted({k for _, k in self.events} - KEY_NAMES)
        if unknown:
            raise ValueError(f"unknown keys {unknown}; known: {', '.join(sorted(KEY_NAMES))}")

    def poll(self, time_s: float) -> list[str]:
        out = []
        while self._next < len(self.events) and self.events[self._next][0] <= time_s + 1e-9:
            out.append(self.events[self._next][1])
            self._next += 1
        return out


@dataclass
class KeyScript:
    """A session's keys for tests and replays: one list of ``(time_s, name)`` per attempt
    (discarded attempts included). Past the last attempt: ``escape`` (the session ends)."""

    attempts: list[list[tuple[float, str]]]

    def attempt(self, index: int) -> ScriptedKeys:
        if index < len(self.attempts):
            return ScriptedKeys(list(self.attempts[index]))
        return ScriptedKeys([(0.0, "escape")])



def load_key_script(path: Path) -> KeyScript:
    """A :class:`KeyScript` from a JSON file: a list of attempts, each a list of
    ``[time_s, key]`` (or one attempt, a list of pairs); BadInput naming what is wrong."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise BadInput(f"--keys {path}: not a readable JSON file ({e})") from None
    if isinstance(data, list) and data and _is_pair(data[0]):
        data = [data]
    if not isinstance(data, list) or not all(
            isinstance(a, list) and all(_is_pair(e) for e in a) for a in data):
        raise BadInput(f"--keys {path}: expected a list of attempts, each a list of "
                       "[time_s, key]")
    try:
        for attempt in data:
            ScriptedKeys([(t, k) for t, k in attempt])
    except ValueError as e:
        raise BadInput(f"--keys {path}: {e}") from None
    return KeyScript([[(float(t), str(k)) for t, k in attempt] for attempt in data])


def _is_pair(x) -> bool:
    return (isinstance(x, list) and len(x) == 2 and isinstance(x[0], (int, float))
            and isinstance(x[1], str))


@dataclass
class HumanOperator:
    """A person at the leader, through keys. ``W_p_tcp``, ``W_R_tcp``: the tcp pose at the reset
    (the target starts there); ``grip_m``: the task's finger opening (holding its tool),
    ``space`` toggles between it and open. After the episode: :attr:`outcome` is "end",
    "discard", "quit" or None (time up); :attr:`log` the keys with the instant they acted at."""

    keys: KeySource
    W_p_tcp: np.ndarray
    W_R_tcp: np.ndarray
    grip_m: float
    step: int = DEFAULT_STEP
    outcome: str | None = None
    log: list[tuple[float, str]] = field(default_factory=list)
    open: bool = False

    def __post_init__(self) -> None:
        self.goal_p = np.array(self.W_p_tcp, dtype=float)
        self.goal_R = np.array(self.W_R_tcp, dtype=float)
        self.cmd_p, self.cmd_R = self.goal_p.copy(), self.goal_R.copy()

    @property
    def step_m(self) -> float:
        return STEPS_M[self.step]

    @property
    def finger_m(self) -> float:
        return FINGER_OPEN_M if self.open else float(self.grip_m)

    def press(self, name: str) -> None:
        """What one key does to the target, the gripper, the step or the episode."""
        if name in MOVES:
            lo, hi = np.array(WORKSPACE_M).T
            self.goal_p = np.clip(self.goal_p + self.step_m * np.array(MOVES[name]), lo, hi)
        elif name in TURNS:
            axis, sign = TURNS[name]
            angle = sign * self.step_m * TURN_PER_M
            turn = (_rot_x(angle), rot_y(angle), rot_z(angle))[axis]
            self.goal_R = turn @ self.goal_R
        elif name == "space":
            self.open = not self.open
        elif name == "equal":
            self.step = min(self.step + 1, len(STEPS_M) - 1)
        elif name == "minus":
            self.step = max(self.step - 1, 0)
        elif name in CONTROL and self.outcome is None:
            self.outcome = CONTROL[name]

    def act(self, view: OperatorView) -> OperatorCommand:
        for name in self.keys.poll(view.time_s):
            self.log.append((round(view.time_s, 6), name))
            self.press(name)
        # the commanded pose follows the target at a hand's pace
        gap = self.goal_p - self.cmd_p
        dist = float(np.linalg.norm(gap))
        reach = SPEED_MPS * DT_S
        self.cmd_p = self.goal_p.copy() if dist <= reach else self.cmd_p + gap * (reach / dist)
        angle = _angle(self.cmd_R, self.goal_R)
        turn = TURN_RAD_S * DT_S
        self.cmd_R = (self.goal_R.copy() if angle <= turn
                      else slerp(self.cmd_R, self.goal_R, turn / angle))
        return OperatorCommand(self.cmd_p.copy(), self.cmd_R.copy(), self.finger_m,
                               done=self.outcome is not None, phase="human")


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _angle(R0: np.ndarray, R1: np.ndarray) -> float:
    """The angle [rad] of the rotation from ``R0`` to ``R1``."""
    cos = (np.trace(R0.T @ R1) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))
