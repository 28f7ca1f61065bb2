"""Stored states -> what a replay draws: pure numpy, no viewer.

A domain's run of states ``(K+1, S)`` becomes a :class:`core.drawing.Drawing` (static parts and
moving parts with a 2D pose per frame, ``core/drawing.py``): the domain's own
``replay_drawing`` (every built-in domain has one, ``core/domains/``, and a plugin may), the
environment's own pictures for a domain with ``render_frames`` (Gymnasium's), else a dot in the
plane of its first two state variables. The viewer (:mod:`app.replay.record`) only places these
parts; it never simulates.
"""

from __future__ import annotations

import numpy as np

from app.domains import check_domain, get_domain
from core.domains import Domain
from core.drawing import GREY, RGB, Drawing, Part, check_frames

__all__ = [
    "RGB",
    "Part",
    "Drawing",
    "drawing",
    "state_plane_drawing",
    "frames_drawing",
    "FRAME_HEIGHT",
    "FRAME_MARGIN",
    "shift",
]

def state_plane_drawing(domain: Domain, states: np.ndarray, color: RGB) -> Drawing:
    """The drawing of a domain that has none of its own (a plugin's, ``docs/domains.md``): a
    dot at the first two state variables, each divided by ``domain.state_scale`` (the second
    is 0 for a one-dimensional state), with its trail and the axes named."""
    s = check_frames(states, domain.state_dim, domain.name)
    scale = np.asarray(domain.state_scale, dtype=np.float64)
    u = s[:, 0] / scale[0]
    z = s[:, 1] / scale[1] if domain.state_dim > 1 else np.zeros(len(s))
    pos = np.stack([u, z], axis=1)
    lo_u, hi_u = min(-1.0, u.min()) - 0.2, max(1.0, u.max()) + 0.2
    lo_z, hi_z = min(-1.0, z.min()) - 0.2, max(1.0, z.max()) + 0.2
    names = domain.state_names
    lines = [(np.array([[lo_u, 0.0], [hi_u, 0.0]]), GREY, 1.0),
             (np.array([[0.0, lo_z], [0.0, hi_z]]), GREY, 1.0)]
    labels = [(names[0], (hi_u - 0.3, 0.08))]
    if domain.state_dim > 1:
        labels.append((names[1], (0.08, hi_z - 0.1)))
    dot = Part("state", "sphere", (0.08, 0.08), color, pos, np.zeros(len(s)))
    return Drawing([dot], lines, labels, trail=pos, extent=(lo_u, hi_u, lo_z, hi_z))


#: height of a picture in the drawing plane (its width follows its aspect), and the margin
#: between it and the coloured border around it
FRAME_HEIGHT = 2.0
FRAME_MARGIN = 0.03 * FRAME_HEIGHT


def frames_drawing(images: np.ndarray, color: RGB) -> Drawing:
    """A run shown as pictures ``images (K+1, H, W, 3)`` uint8, framed in the run's colour."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"frames must be (K+1, H, W, 3) uint8, got {images.shape} {images.dtype}")
    h, m = FRAME_HEIGHT, FRAME_MARGIN
    w = h * images.shape[2] / images.shape[1]
    border = np.array([[-m, -m], [w + m, -m], [w + m, h + m], [-m, h + m], [-m, -m]])
    return Drawing([], [(border, color, 4.0)], extent=(-m, w + m, -m, h + m), images=images)


def drawing(domain: str, states: np.ndarray, color: RGB = (40, 90, 200)) -> Drawing:
    """The :class:`Drawing` of ``states (K+1, S)`` in ``domain``: the domain's own
    ``replay_drawing(states, color)`` if it has one (every built-in domain), the environment's
    own pictures for a domain with ``render_frames(states)`` (Gymnasium's), else
    :func:`state_plane_drawing`; ``ValueError`` for an unknown domain."""
    check_domain(domain)
    d = get_domain(domain)
    own = getattr(d, "replay_drawing", None)
    if own is not None:
        return own(states, color)
    frames = getattr(d, "render_frames", None)
    if frames is not None:
        return frames_drawing(frames(check_frames(states, d.state_dim, d.name)), color)
    return state_plane_drawing(d, states, color)


def shift(d: Drawing, du: float) -> Drawing:
    """The same drawing moved by ``du`` along u (to place A and B side by side)."""
    off = np.array([du, 0.0])
    return Drawing(
        parts=[Part(p.name, p.shape, p.size, p.color, p.position + off, p.angle) for p in d.parts],
        lines=[(pts + off, c, w) for pts, c, w in d.lines],
        labels=[(t, (u + du, z)) for t, (u, z) in d.labels],
        trail=None if d.trail is None else d.trail + off,
        extent=(d.extent[0] + du, d.extent[1] + du, d.extent[2], d.extent[3]),
        images=d.images,
    )
