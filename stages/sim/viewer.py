"""The MuJoCo viewer at the leader: the scene, the follower's force made visible, the keys, and
the wall clock.

:class:`ForceOverlay` is what is drawn over the scene, built with no window (the tests check
it so): the force felt at the leader's handle as an arrow at the tool (drawn 6 cm beside it,
towards the camera, so that the hand does not hide it; green, amber from 60% of the task's
force cap, red past it), the tcp target as a small yellow sphere (user geoms of
``viewer.user_scn``), and a force scope (an ``MjvFigure``: the contact force on the tool and
the felt force over the last seconds, in newtons, the task's force cap as a red line). :class:`ViewerSession` opens
``mujoco.viewer.launch_passive`` on the env's model and data, feeds its key callback into a
:class:`~stages.sim.human.KeyQueue`, and at every operator tick of
:func:`~stages.sim.teleop.run_episode` (its ``on_tick``) paces the loop so that simulated time
runs with the wall clock, redraws at ``FRAME_HZ`` and shows the countdown between episodes.

The viewer's own single-letter shortcuts toggle display flags (``w`` wireframe, ``c`` contact
points, ...), and every letter is one of them; the letters the keymap uses get their flags put
back at each frame, so a key moves the arm and nothing else. Backspace resets the simulation in
the viewer; the episode it hits is discarded (:data:`stages.sim.human.CONTROL`).
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from collections.abc import Callable

import mujoco
import numpy as np

from stages.common.errors import BadInput
from stages.sim.human import MOVES, TURNS, HumanOperator, KeyQueue

ARROW_M_PER_N = 0.02  # [m/N] the arrow's length: 2 cm a newton (out of the hand from 5 N) ...
ARROW_MAX_M = 0.4  # [m] ... up to this
ARROW_MIN_N = 0.3  # [N] below it no arrow (the observer's noise)
ARROW_ASIDE_M = 0.06  # [m] the arrow starts this far beside the tool, towards the camera
HISTORY_S = 5.0  # [s] the scope's time span
SCOPE_EVERY_S = 0.02  # [s] one scope point per 20 ms
FRAME_HZ = 60.0  # [Hz] viewer redraws
SCOPE_FLOOR_N = 20.0  # [N] the scope's full scale at least (or 1.5 x the cap)
CAMERA = {"lookat": (0.45, 0.0, 0.1), "distance": 1.1, "azimuth": 55.0, "elevation": -25.0}
GREEN, AMBER, RED = (0.2, 0.85, 0.3, 0.9), (1.0, 0.65, 0.1, 0.9), (0.95, 0.15, 0.1, 0.95)


class ForceOverlay:
    """The force made perceptible. ``cap_n``: the task's force cap [N] (0: none)."""

    def __init__(self, cap_n: float = 0.0):
        self.cap_n = float(cap_n)
        self.scale_n = max(SCOPE_FLOOR_N, 1.5 * self.cap_n)
        self.history: deque[tuple[float, float, float]] = deque()
        self.felt = np.zeros(3)
        self.contact_n = 0.0
        self.figure = mujoco.MjvFigure()
        self._setup_figure()

    def _setup_figure(self) -> None:
        fig = self.figure
        fig.title = "force [N]"
        fig.xlabel = "time [s]"
        fig.flg_extend = 0
        fig.flg_legend = 1
        fig.gridsize = np.array([6, 5])
        fig.range = np.array([[-HISTORY_S, 0.0], [0.0, self.scale_n]])
        fig.figurergba = np.array([0.0, 0.0, 0.0, 0.55], dtype=np.float32)
        for i, (name, rgb) in enumerate((("contact", (0.3, 0.7, 1.0)), ("felt", GREEN[:3]),
                                         ("cap", RED[:3]))):
            fig.linename[i] = name
            fig.linergb[i] = rgb
        fig.linewidth = 2.0

    def reset(self) -> None:
        self.history.clear()
        self.felt, self.contact_n = np.zeros(3), 0.0

    def update(self, time_s: float, felt: np.ndarray, contact_n: float) -> None:
        """One reading: the felt force (3,) [N], world frame, and the contact force [N]."""
        self.felt, self.contact_n = np.asarray(felt, dtype=float), float(contact_n)
        if not self.history or time_s - self.history[-1][0] >= SCOPE_EVERY_S - 1e-9:
            self.history.append((time_s, self.contact_n, float(np.linalg.norm(self.felt))))
        while self.history and self.history[0][0] < time_s - HISTORY_S:
            self.history.popleft()

    def colour(self, force_n: float) -> tuple[float, ...]:
        if self.cap_n <= 0:
            return GREEN
        return GREEN if force_n < 0.6 * self.cap_n else AMBER if force_n < self.cap_n else RED

    def draw(self, scn: mujoco.MjvScene, tcp_pos: np.ndarray, target_pos: np.ndarray,
             aside: np.ndarray | None = None) -> None:
        """``scn``'s geoms: the arrow of the felt force, from the tcp moved by ``aside`` [m]
        (default none; the viewer moves it out of the hand, towards its camera), and the
        target sphere."""
        scn.ngeom = 0
        force = float(np.linalg.norm(self.felt))
        if force >= ARROW_MIN_N and scn.maxgeom > scn.ngeom:
            base = np.asarray(tcp_pos, float) + (0.0 if aside is None else np.asarray(aside))
            length = min(ARROW_MAX_M, ARROW_M_PER_N * force)
            geom = scn.geoms[scn.ngeom]
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_ARROW, np.zeros(3), np.zeros(3),
                                np.eye(3).ravel(), np.array(self.colour(self.contact_n), np.float32))
            mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_ARROW, 0.008, base,
                                 base + self.felt / force * length)
            scn.ngeom += 1
        if scn.maxgeom > scn.ngeom:
            mujoco.mjv_initGeom(scn.geoms[scn.ngeom], mujoco.mjtGeom.mjGEOM_SPHERE,
                                np.array([0.006, 0.0, 0.0]), np.asarray(target_pos, float),
                                np.eye(3).ravel(), np.array([1.0, 1.0, 0.2, 0.5], np.float32))
            scn.ngeom += 1

    def fill_figure(self) -> mujoco.MjvFigure:
        """The scope's lines from the history: contact, felt, and the cap."""
        fig = self.figure
        if self.history:
            now = self.history[-1][0]
            h = np.array(self.history)[-(mujoco.mjMAXLINEPNT - 1):]
            for line, column in ((0, 1), (1, 2)):
                n = len(h)
                fig.linedata[line, 0:2 * n:2] = h[:, 0] - now
                fig.linedata[line, 1:2 * n:2] = np.minimum(h[:, column], self.scale_n)
                fig.linepnt[line] = n
        if self.cap_n > 0:
            fig.linedata[2, :4] = (-HISTORY_S, self.cap_n, 0.0, self.cap_n)
            fig.linepnt[2] = 2
        return fig

    def readout(self, peak_n: float) -> str:
        """The numbers, one per line."""
        cap = f"{self.cap_n:.0f} N" if self.cap_n > 0 else "none"
        return (f"{float(np.linalg.norm(self.felt)):5.1f} N\n{self.contact_n:5.1f} N\n"
                f"{peak_n:5.1f} N\n{cap}")


READOUT_LABELS = "felt (arrow)\ncontact\npeak\ncap"
HELP = ("w/s a/d r/f  move\nz/x t/g c/v  turn\nspace  gripper\n= / -  step\n"
        "right  keep\nleft  redo\nesc  quit")


def guarded_flags() -> tuple[list[int], list[int]]:
    """The viewer's visualisation and rendering flags whose shortcut is a key of the keymap."""
    letters = {k.upper() for k in (*MOVES, *TURNS)}
    vis = [i for i, s in enumerate(mujoco.mjVISSTRING) if s[2] in letters]
    rnd = [i for i, s in enumerate(mujoco.mjRNDSTRING) if s[2] in letters]
    return vis, rnd


def check_display() -> None:
    """BadInput unless a GLFW window can be opened (the viewer would abort the process) and the
    cameras render through something else than GLFW (beside the viewer's GLFW thread the
    offscreen renderer's GLFW context crashed 1 run in 3 under Xvfb, never with EGL)."""
    if os.environ.get("MUJOCO_GL", "").lower() == "glfw":
        raise BadInput("MUJOCO_GL=glfw: the cameras would render through GLFW beside the "
                       "viewer's own GLFW thread, which is not safe; use MUJOCO_GL=egl (the "
                       "default of craft) or osmesa")
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise BadInput("the keyboard operator drives the arm in the MuJoCo viewer, which needs a "
                       "display: DISPLAY and WAYLAND_DISPLAY are unset (run it on a desktop, "
                       "over ssh -X, or under xvfb-run)")
    import glfw

    if not glfw.init():
        raise BadInput(f"the MuJoCo viewer needs a display: GLFW could not open "
                       f"{os.environ.get('DISPLAY') or os.environ.get('WAYLAND_DISPLAY')}")
    glfw.terminate()


class ViewerSession:
    """The passive viewer on ``env``'s model and data, its keys into ``keys``; ``cap_n`` and
    ``contact`` (() -> the contact force [N]) for the overlay; ``title``: the first line of
    the status text."""

    def __init__(self, env, keys: KeyQueue, cap_n: float, contact: Callable[[], float],
                 title: str):
        import mujoco.viewer

        check_display()
        self.env, self.keys, self.contact, self.title = env, keys, contact, title
        self.overlay = ForceOverlay(cap_n)
        before = set(threading.enumerate())
        self.handle = mujoco.viewer.launch_passive(env.model, env.data, key_callback=keys.push,
                                                   show_left_ui=False, show_right_ui=False)
        self._threads = [t for t in threading.enumerate() if t not in before]
        cam = self.handle.cam
        cam.lookat[:] = CAMERA["lookat"]
        cam.distance, cam.azimuth, cam.elevation = (CAMERA["distance"], CAMERA["azimuth"],
                                                    CAMERA["elevation"])
        self.vis_flags, self.rnd_flags = guarded_flags()
        with self.handle.lock():
            self.vis_saved = self.handle.opt.flags.copy()
            self.rnd_saved = self.handle.user_scn.flags.copy()
        self.operator: HumanOperator | None = None
        self.status = ""
        self.t0 = time.perf_counter()
        self.last_frame = 0.0

    def running(self) -> bool:
        return self.handle.is_running()

    def _frame(self, texts: list[tuple], figure: bool) -> None:
        """Redraw: the overlay, the guarded flags put back, the state copied to the viewer."""
        h, env = self.handle, self.env
        target = self.operator.goal_p if self.operator is not None else env.follower.tcp_pos
        with h.lock():
            h.opt.flags[self.vis_flags] = self.vis_saved[self.vis_flags]
            if self.rnd_flags and np.any(h.user_scn.flags[self.rnd_flags]
                                         != self.rnd_saved[self.rnd_flags]):
                h.user_scn.flags[self.rnd_flags] = self.rnd_saved[self.rnd_flags]
            self.overlay.draw(h.user_scn, env.follower.tcp_pos, target, self._aside())
        h.set_texts(texts)
        if figure:
            port = h.viewport
            if port is not None and port.width > 0:
                w, hgt = max(240, port.width // 3), max(160, port.height // 3)
                h.set_figures((mujoco.MjrRect(0, 0, w, hgt), self.overlay.fill_figure()))
        else:
            h.clear_figures()
        h.sync()
        self.last_frame = time.perf_counter()

    def _aside(self) -> np.ndarray:
        """``ARROW_ASIDE_M`` horizontally from the tool towards the camera (wherever the person
        turned it)."""
        azimuth = np.deg2rad(self.handle.cam.azimuth)
        return -ARROW_ASIDE_M * np.array([np.cos(azimuth), np.sin(azimuth), 0.0])

    def countdown(self, seconds: float, message: str) -> bool:
        """Show the reset scene and ``message`` for ``seconds``; False if the person quit (esc
        or the window closed) meanwhile. Other keys pressed now are dropped."""
        self.operator = None
        self.overlay.reset()
        end = time.perf_counter() + max(0.0, seconds)
        while True:
            if not self.running() or "escape" in self.keys.poll():
                return False
            left = end - time.perf_counter()
            if left <= 0:
                return True
            big = (mujoco.mjtFont.mjFONT_BIG, mujoco.mjtGridPos.mjGRID_TOP,
                   f"next episode in {int(np.ceil(left))}", "")
            self._frame([big, (mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT,
                               message, ""),
                         (mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_BOTTOMRIGHT,
                          HELP, "")], figure=False)
            time.sleep(min(left, 1.0 / FRAME_HZ))

    def start(self, operator: HumanOperator, status: str) -> None:
        """An episode begins now (the wall clock of its pacing starts)."""
        self.operator, self.status = operator, status
        self.overlay.reset()
        self.t0 = time.perf_counter()

    def on_tick(self, env, view, command) -> None:
        """``run_episode``'s hook: read the force, keep time with the wall clock, redraw."""
        self.overlay.update(view.time_s, view.felt_force, self.contact())
        if not self.running() and self.operator is not None:
            self.operator.press("escape")  # the window was closed: the session ends
            return
        now = time.perf_counter()
        ahead = self.t0 + view.time_s - now
        if ahead > 0:
            time.sleep(ahead)
        if now - self.last_frame < 1.0 / FRAME_HZ:
            return
        self._frame(self.texts(view.time_s, now), figure=True)

    def texts(self, time_s: float, now: float) -> list[tuple]:
        op, limit = self.operator, self.env.task.max_duration_s
        rtf = time_s / max(now - self.t0, 1e-6)
        grip = "open" if op is not None and op.open else "grip"
        step = op.step_m * 1000 if op is not None else 0.0
        status = (f"{self.title}\n{self.status}\n{time_s:5.1f} / {limit:.0f} s  "
                  f"(x{min(rtf, 9.9):.1f} real time)\nstep {step:g} mm  gripper {grip}")
        normal = mujoco.mjtFont.mjFONT_NORMAL
        return [(normal, mujoco.mjtGridPos.mjGRID_TOPLEFT, status, ""),
                (normal, mujoco.mjtGridPos.mjGRID_TOPRIGHT, READOUT_LABELS,
                 self.overlay.readout(self.env.peak_force_n)),
                (normal, mujoco.mjtGridPos.mjGRID_BOTTOMRIGHT, HELP, "")]

    def close(self) -> None:
        """Close the window and wait for the viewer's thread to end: a process that exits while
        it is still tearing GLFW down may crash (1 exit in 3 under Xvfb)."""
        self.handle.close()
        for thread in self._threads:
            thread.join(timeout=10.0)
