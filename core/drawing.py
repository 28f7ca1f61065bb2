"""What a replay draws of a run: parts with a pose per frame, in a vertical plane. Pure numpy.

A domain that can be drawn has a method ``replay_drawing(states (K+1, S), color) -> Drawing``
(the built-in domains, and any plugin's, ``docs/domains.md``): static parts (track, hill,
target line, ...) and moving parts, each with a 2D pose per frame in a vertical drawing plane
(``u`` to the right, ``z`` up, metres or the domain's own length unit). The viewer
(:mod:`app.replay`) only places these parts; it never simulates.

Angles are planar, counter-clockwise from the ``+u`` axis, in radians. A box's long side lies along
its local ``+u`` axis, so a box at angle π/2 stands upright.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["RGB", "Part", "Drawing", "DARK", "GREY", "RED", "GREEN", "check_frames", "segment"]

RGB = tuple[int, int, int]

#: the colours of a drawing's fixed parts (a run's own colour is the viewer's)
DARK: RGB = (60, 60, 60)
GREY: RGB = (170, 170, 170)
RED: RGB = (200, 40, 40)
GREEN: RGB = (40, 150, 60)


@dataclass(frozen=True)
class Part:
    """One moving part. ``position``: ``(K+1, 2)`` centre in the plane; ``angle``: ``(K+1,)``.

    ``shape`` is ``"box"`` (``size`` = (length along local u, thickness)) or ``"sphere"``
    (``size`` = (radius, radius)).
    """

    name: str
    shape: str
    size: tuple[float, float]
    color: RGB
    position: np.ndarray
    angle: np.ndarray


@dataclass(frozen=True)
class Drawing:
    """Everything a replay of one trajectory shows.

    - ``parts``: moving parts, all with the same number of frames ``K+1``
    - ``lines``: static polylines, each ``(n, 2)``, with a colour and a width in pixels
    - ``labels``: static texts at a point of the plane
    - ``trail``: ``(K+1, 2)`` path of the part that tells the story (drawn faintly), or ``None``
    - ``extent``: ``(u_min, u_max, z_min, z_max)`` the camera must show
    - ``images``: ``(K+1, H, W, 3)`` uint8 pictures shown one per frame over the whole extent
      (an environment's own ``rgb_array`` frames), or ``None``
    """

    parts: list[Part]
    lines: list[tuple[np.ndarray, RGB, float]] = field(default_factory=list)
    labels: list[tuple[str, tuple[float, float]]] = field(default_factory=list)
    trail: np.ndarray | None = None
    extent: tuple[float, float, float, float] = (-1.0, 1.0, -1.0, 1.0)
    images: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.images) if self.images is not None else len(self.parts[0].position)


def check_frames(states: np.ndarray, width: int, domain: str) -> np.ndarray:
    """``states`` as a finite ``(K+1, width)`` float64 array (K+1 >= 1), else ``ValueError``
    naming ``domain``."""
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width or len(arr) < 1:
        raise ValueError(f"states for {domain} must have shape (K+1, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"states for {domain} must be finite")
    return arr


def segment(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``(n, 2)`` and angle ``(n,)`` of a box spanning ``start`` -> ``end`` (both ``(n, 2)``)."""
    d = end - start
    return (start + end) / 2.0, np.arctan2(d[:, 1], d[:, 0])
