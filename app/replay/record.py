"""Viser recordings (``.viser`` bytes) of stored trajectories, and their on-disk cache.

A recording is a pure function of stored states: :func:`app.replay.poses.drawing` gives the
poses, this module only places boxes, spheres, lines and labels in a viser scene and records one
frame per step at the domain's ``dt`` (real time), then holds the last frame briefly so the loop
is readable. The client shipped in the viser wheel plays a recording in an iframe
(``/viser-client/index.html?playbackPath=...``) with its own play/pause, loop and speed bar.

Recording is global to a viser server, so one private recorder server (127.0.0.1, any free port,
never visited by a browser) is used behind a lock and its scene is reset before each recording.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import threading
from collections.abc import Callable, Sequence
from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING, TypeAlias

import numpy as np

from app.replay.poses import FRAME_MARGIN, RGB, Drawing, drawing, shift
from core.domains import Domain
from core.rollout import rollout

if TYPE_CHECKING:  # viser itself is imported on the first recording: a server that records none
    import viser  # does not pay for its import

log = logging.getLogger(__name__)

__all__ = [
    "Recorder",
    "ReplayCache",
    "Replays",
    "COLOR_A",
    "COLOR_B",
    "record_pair",
    "record_episode",
    "episode_frames",
    "policy_episode",
    "VISER_VERSION",
]

VISER_VERSION: str = version("viser")
COLOR_A: RGB = (40, 90, 200)  # blue, matches the page's "A is better" button
COLOR_B: RGB = (220, 110, 20)  # orange, matches "B is better"
#: seconds the last frame is held before the recording loops
HOLD_SECONDS = 0.6
#: assumed width / height of the replay area, used to fit the camera (static/style.css)
VIEW_ASPECT = 2.0
_FOV = np.deg2rad(12.0)  # narrow field of view from far away: looks nearly orthographic
#: a directional light shines along its local −z: turned to shine along +y, from the camera
_LIGHT_WXYZ = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])
#: an image node follows the camera convention (+x right, +y down, seen along +z): a quarter
#: turn the other way about +x stands it in the u-z plane, upright, seen from the camera at −y
_IMAGE_WXYZ = np.array([np.cos(np.pi / 4), -np.sin(np.pi / 4), 0.0, 0.0])
_PANEL_GAP = 0.25  # fraction of a panel's width left between A and B


def _wxyz(angle: np.ndarray) -> np.ndarray:
    """Planar angle(s) ``(n,)`` in the u–z plane -> quaternions ``(n, 4)``: rotation about −y."""
    a = np.asarray(angle, dtype=np.float64)
    return np.stack([np.cos(a / 2), np.zeros_like(a), -np.sin(a / 2), np.zeros_like(a)], axis=-1)


def _xyz(uz: np.ndarray, y: float = 0.0) -> np.ndarray:
    """Plane points ``(..., 2)`` -> 3D points ``(..., 3)`` at depth ``y`` (camera looks along +y)."""
    uz = np.asarray(uz, dtype=np.float64)
    return np.stack([uz[..., 0], np.full(uz.shape[:-1], y), uz[..., 1]], axis=-1)


def _polyline_segments(points: np.ndarray) -> np.ndarray:
    """``(n, 2)`` polyline -> ``(n-1, 2, 3)`` segments for ``add_line_segments``."""
    p = _xyz(points)
    return np.stack([p[:-1], p[1:]], axis=1)


def _lighter(color: RGB, f: float = 0.6) -> RGB:
    r, g, b = color
    return (int(r + (255 - r) * f), int(g + (255 - g) * f), int(b + (255 - b) * f))


class Recorder:
    """Makes recordings with one private viser server; safe to call from any thread.

    The server starts on first use; :meth:`close` stops it.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._server: viser.ViserServer | None = None

    def _get_server(self) -> viser.ViserServer:
        if self._server is None:
            import viser

            self._server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        return self._server

    def close(self) -> None:
        with self._lock:
            if self._server is not None:
                self._server.stop()
                self._server = None

    def record(self, panels: Sequence[tuple[str, Drawing]], dt: float,
               caption: str = "", hold: float = HOLD_SECONDS) -> bytes:
        """Record ``panels`` (label, drawing) side by side, left to right, played in step.

        Every drawing must have the same number of frames. One frame per ``dt`` seconds.
        """
        if not panels:
            raise ValueError("nothing to record: no panels")
        n = {d.n_frames for _, d in panels}
        if len(n) != 1:
            raise ValueError(f"panels must have the same number of frames, got {sorted(n)}")
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        placed = _place(panels)
        with self._lock:
            server = self._get_server()
            server.scene.reset()
            server.scene.set_up_direction("+z")
            # No image-based lighting: the client's environment map costs seconds of main thread
            # per page in software WebGL (headless Chromium) and adds nothing to flat 2D drawings.
            server.scene.configure_environment_map(hdri=None)
            server.scene.configure_default_lights(enabled=False)
            server.scene.add_light_ambient("/light/ambient", intensity=1.6)
            server.scene.add_light_directional("/light/front", intensity=1.2,
                                               wxyz=tuple(_LIGHT_WXYZ))
            _set_camera(server, _union_extent([d for _, d in placed]))
            handles = _draw_static(server, placed, caption)
            ser = server.get_scene_serializer()
            n_frames = placed[0][1].n_frames
            for k in range(n_frames):
                with server.atomic():
                    for (_, d), (hs, image) in zip(placed, handles, strict=True):
                        for part, h in zip(d.parts, hs, strict=True):
                            h.position = tuple(_xyz(part.position[k]))
                            h.wxyz = tuple(_wxyz(part.angle[k]))
                        if image is not None and d.images is not None and k:
                            image.image = d.images[k]
                ser.insert_sleep(dt)
            ser.insert_sleep(hold)
            data = ser.serialize()
            server.scene.reset()
        return data


def _place(panels: Sequence[tuple[str, Drawing]]) -> list[tuple[str, Drawing]]:
    """Shift the panels so they sit left to right, centred on u = 0."""
    widths = [d.extent[1] - d.extent[0] for _, d in panels]
    gap = _PANEL_GAP * max(widths)
    total = sum(widths) + gap * (len(widths) - 1)
    out = []
    left = -total / 2
    for (label, d), w in zip(panels, widths, strict=True):
        out.append((label, shift(d, left - d.extent[0])))
        left += w + gap
    return out


def _union_extent(ds: Sequence[Drawing]) -> tuple[float, float, float, float]:
    e = np.array([d.extent for d in ds])
    return (e[:, 0].min(), e[:, 1].max(), e[:, 2].min(), e[:, 3].max())


def _set_camera(server: viser.ViserServer, extent: tuple[float, float, float, float]) -> None:
    u0, u1, z0, z1 = extent
    z1 += 0.18 * (z1 - z0)  # room for the A / B labels above the drawings
    cu, cz = (u0 + u1) / 2, (z0 + z1) / 2
    half_h = max((z1 - z0) / 2, (u1 - u0) / 2 / VIEW_ASPECT) * 1.06
    dist = half_h / np.tan(_FOV / 2)
    cam = server.initial_camera
    cam.fov = float(_FOV)
    cam.position = (cu, -dist, cz)
    cam.look_at = (cu, 0.0, cz)
    cam.up = (0.0, 0.0, 1.0)
    cam.near = float(dist / 10)
    cam.far = float(dist * 10)


#: what draws a moving part: a box or a sphere
_PartHandle: TypeAlias = "viser.BoxHandle | viser.IcosphereHandle"


def _draw_static(server: viser.ViserServer, placed: list[tuple[str, Drawing]],
                 caption: str) -> list[tuple[list[_PartHandle], viser.ImageHandle | None]]:
    """Draw the fixed parts and create the moving ones; returns per panel the moving parts'
    handles and its picture's (``None`` without pictures)."""
    scene = server.scene
    all_handles = []
    for i, (label, d) in enumerate(placed):
        root = f"/p{i}"
        for j, (pts, color, width) in enumerate(d.lines):
            scene.add_line_segments(f"{root}/line{j}", _polyline_segments(pts), color,
                                    thickness=width, thickness_units="screen")
        if d.trail is not None and len(d.trail) > 1:
            color = d.parts[0].color
            scene.add_line_segments(f"{root}/trail", _polyline_segments(d.trail),
                                    _lighter(color), thickness=2.0, thickness_units="screen")
        for j, (text, (u, z)) in enumerate(d.labels):
            scene.add_label(f"{root}/text{j}", text, position=(u, 0.0, z), font_screen_scale=1.1)
        u0, u1, _, z1 = d.extent
        if label:
            scene.add_label(f"{root}/title", label, position=((u0 + u1) / 2, 0.0, z1),
                            anchor="bottom-center", font_screen_scale=2.2)
        hs: list[_PartHandle] = []
        for part in d.parts:
            name = f"{root}/{part.name}"
            pos = tuple(_xyz(part.position[0]))
            wxyz = tuple(_wxyz(part.angle[0]))
            if part.shape == "box":
                length, thick = part.size
                hs.append(scene.add_box(name, part.color, (length, thick, thick),
                                        position=pos, wxyz=wxyz, cast_shadow=False,
                                        receive_shadow=False))
            elif part.shape == "sphere":
                hs.append(scene.add_icosphere(name, part.size[0], part.color, position=pos,
                                              cast_shadow=False, receive_shadow=False))
            else:
                raise ValueError(f"unknown part shape {part.shape!r} of {part.name!r}")
        image = None
        if d.images is not None:  # the picture faces the camera
            (u0, u1, z0, z1), m = d.extent, FRAME_MARGIN
            image = scene.add_image(f"{root}/frame", d.images[0], u1 - u0 - 2 * m,
                                    z1 - z0 - 2 * m, format="jpeg", jpeg_quality=80,
                                    position=((u0 + u1) / 2, 0.0, (z0 + z1) / 2),
                                    wxyz=tuple(_IMAGE_WXYZ), cast_shadow=False,
                                    receive_shadow=False)
        all_handles.append((hs, image))
    if caption:
        ext = _union_extent([d for _, d in placed])
        scene.add_label("/caption", caption, position=(ext[0], 0.0, ext[3] + 0.15 * (ext[3] - ext[2])),
                        anchor="bottom-left", font_screen_scale=1.1)
    return all_handles


def _pad(states: np.ndarray, n: int) -> np.ndarray:
    """Repeat the last row of ``states (k, S)`` up to ``n`` rows (a finished run stays put)."""
    states = np.asarray(states, dtype=np.float64)
    if len(states) >= n:
        return states
    return np.concatenate([states, np.repeat(states[-1:], n - len(states), axis=0)])


def record_pair(recorder: Recorder, domain: str, dt: float, states_a: np.ndarray,
                states_b: np.ndarray) -> bytes:
    """One recording of a query: ``states_a`` ``(K+1, S)`` on the left as "A", B on the right."""
    n = max(len(states_a), len(states_b))
    da = drawing(domain, _pad(states_a, n), COLOR_A)
    db = drawing(domain, _pad(states_b, n), COLOR_B)
    return recorder.record([("A", da), ("B", db)], dt)


def episode_frames(states: np.ndarray, terminal: np.ndarray, dt: float,
                   max_seconds: float = 60.0, min_frame_seconds: float = 1 / 30) -> tuple[np.ndarray, float]:
    """Trim an episode's ``states (T+1, S)`` for replay; returns ``(frames (n, S), seconds per frame)``.

    Cut one step after the first terminal state (``terminal (T+1,)`` bool), keep at most
    ``max_seconds`` of simulated time, and keep every ``stride``-th state so that a frame lasts at
    least ``min_frame_seconds`` (the replay stays real time).
    """
    states = np.asarray(states, dtype=np.float64)
    hit = np.flatnonzero(terminal)
    end = len(states) if len(hit) == 0 else int(hit[0]) + 1
    end = min(end, int(round(max_seconds / dt)) + 1)
    stride = max(1, int(np.ceil(min_frame_seconds / dt)))
    idx = np.arange(0, end, stride)
    if idx[-1] != end - 1:
        idx = np.append(idx, end - 1)
    return states[idx], dt * stride


def policy_episode(domain: Domain, theta: np.ndarray, rng: np.random.Generator,
                   max_seconds: float = 60.0) -> tuple[np.ndarray, float, float]:
    """Simulate one episode of policy ``theta (A, F)`` from P0 with :func:`core.rollout.rollout`.

    At most ``domain.T`` steps and ``max_seconds`` of simulated time (Bicycle's T = 30000 steps
    would be 5 minutes). Returns ``(frames (n, S), seconds per frame, seconds simulated)`` as
    :func:`episode_frames` trims them.
    """
    steps = int(min(domain.T, round(max_seconds / domain.dt)))
    start = domain.sample_start(1, rng)
    states = rollout(domain, theta, start, 1, steps, rng).states[0, 0, 0]
    # a stateful domain's replay rebuilds each state from the one before: keep every step
    min_frame = domain.dt if domain.stateful else 1 / 30
    frames, frame_dt = episode_frames(states, domain.terminal(states), domain.dt, max_seconds,
                                      min_frame)
    return frames, frame_dt, frame_dt * (len(frames) - 1)


def record_episode(recorder: Recorder, domain: str, dt: float, states: np.ndarray,
                   caption: str = "") -> bytes:
    """One recording of a single run, ``states (n, S)``, one frame per ``dt`` seconds."""
    return recorder.record([("", drawing(domain, states, COLOR_A))], dt, caption=caption,
                           hold=1.0)


class Replays:
    """The app's replay state: one recorder and the on-disk cache under ``data_dir``. Built in the
    app's lifespan (the recorder starts its viser server on first use), closed at shutdown."""

    def __init__(self, data_dir: str | os.PathLike[str]) -> None:
        self.recorder = Recorder()
        self.cache = ReplayCache(data_dir)

    def close(self) -> None:
        self.recorder.close()


class ReplayCache:
    """Recordings on disk under ``root/replays/viser-<version>/``, built once, rebuildable.

    Deleting the folder (or upgrading viser) only costs re-recording from the stored states.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root) / "replays" / f"viser-{VISER_VERSION}"
        self._lock = threading.Lock()
        self._building: dict[Path, threading.Lock] = {}
        #: how often each folder was removed; a build that saw another count does not write
        self._removals: dict[Path, int] = {}

    def path(self, *key: str | int) -> Path:
        parts = [str(k) for k in key]
        for p in parts:
            if not p or "/" in p or "\\" in p or p.startswith("."):
                raise ValueError(f"bad replay cache key part {p!r}")
        return self.root.joinpath(*parts[:-1], parts[-1] + ".viser")

    def remove(self, *key: str | int) -> None:
        """Delete every recording filed under ``key`` (a session id: all of its replays)."""
        folder = self.path(*key).with_suffix("")
        with self._lock:  # no write of a build in progress can land between these two
            self._removals[folder] = self._removals.get(folder, 0) + 1
            shutil.rmtree(folder, ignore_errors=True)

    def _removal_counts(self, path: Path) -> tuple[int, ...]:
        return tuple(self._removals.get(p, 0) for p in path.parents)

    def get_or_build(self, path: Path, build: Callable[[], bytes]) -> bytes:
        """The cached bytes at ``path``, or ``build()`` them once (concurrent callers wait).

        A build whose folder was :meth:`remove`-d while it ran returns its bytes unstored, so a
        deleted session's folder is not re-created by a replay that was being recorded. So does
        one that the disk cannot take (full, failing): a cache is not worth an error.
        """
        if path.exists():
            return path.read_bytes()
        with self._lock:
            key_lock = self._building.setdefault(path, threading.Lock())
            removals = self._removal_counts(path)
        with key_lock:
            if path.exists():
                return path.read_bytes()
            data = build()
            with self._lock:
                if self._removal_counts(path) == removals:
                    self._store(path, data)
        with self._lock:
            self._building.pop(path, None)
        return data

    @staticmethod
    def _store(path: Path, data: bytes) -> None:
        """Write ``data`` to ``path`` whole (a temporary file renamed), or not at all."""
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except OSError as exc:
            log.warning("the replay %s is served without being cached: %s", path.name, exc)
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
