"""Stored states -> what a replay draws: pure numpy, no viewer.

Each domain maps a trajectory's states ``(K+1, S)`` to a :class:`Drawing`: static parts (track,
hill, target line, ...) and moving parts, each with a 2D pose per frame in a vertical drawing
plane (``u`` to the right, ``z`` up, metres or the domain's own length unit). The viewer
(:mod:`app.replay.record`) only places these parts; it never simulates.

Angles are planar, counter-clockwise from the ``+u`` axis, in radians. A box's long side lies along
its local ``+u`` axis, so a box at angle π/2 stands upright.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from core.domains import Domain
from core.domains.acrobot import Acrobot
from core.domains.bicycle import Bicycle
from core.domains.cart_pole import CartPole
from core.domains.mountain_car import MountainCar

__all__ = [
    "Part",
    "Drawing",
    "STATE_DIMS",
    "drawing",
    "state_plane_drawing",
    "frames_drawing",
    "FRAME_HEIGHT",
    "FRAME_MARGIN",
    "mountain_car_height",
    "cart_pole_drawing",
    "acrobot_drawing",
    "mountain_car_drawing",
    "bicycle_drawing",
    "shift",
]

RGB = tuple[int, int, int]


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


#: state width of each drawable domain
STATE_DIMS: dict[str, int] = {
    "mountain_car": 2,
    "cart_pole": 4,
    "cart_pole_pymunk": 4,
    "acrobot": 4,
    "acrobot_pymunk": 4,
    "bicycle": 5,
}

_DARK: RGB = (60, 60, 60)
_GREY: RGB = (170, 170, 170)
_RED: RGB = (200, 40, 40)
_GREEN: RGB = (40, 150, 60)


def _check(states: np.ndarray, width: int, domain: str) -> np.ndarray:
    arr = np.asarray(states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width or len(arr) < 1:
        raise ValueError(f"states for {domain} must have shape (K+1, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"states for {domain} must be finite")
    return arr


def _segment(start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``(n, 2)`` and angle ``(n,)`` of a box spanning ``start`` -> ``end`` (both ``(n, 2)``)."""
    d = end - start
    return (start + end) / 2.0, np.arctan2(d[:, 1], d[:, 0])


# ---- Cart-Pole -------------------------------------------------------------------------------
# the drawings' sizes are the domains' own constants (one home for each)
CART_POLE_LIMIT = CartPole.x_threshold  # m, |x| beyond this is a failure (Gymnasium)
CART_POLE_POLE_LENGTH = 2 * CartPole.length  # m, twice Gymnasium's half-length
_CART_W, _CART_H = 0.5, 0.3


def cart_pole_drawing(states: np.ndarray, color: RGB) -> Drawing:
    """Cart-Pole from ``(K+1, 4)`` states (x, ẋ, θ, θ̇), θ = 0 upright, θ > 0 leaning to +x.

    The cart's centre sits at (x, 0); the pole's pivot is the cart's centre and its tip is at
    (x + L sinθ, L cosθ) with L = 1 m.
    """
    s = _check(states, 4, "cart_pole")
    x, theta = s[:, 0], s[:, 2]
    pivot = np.stack([x, np.zeros_like(x)], axis=1)
    tip = pivot + CART_POLE_POLE_LENGTH * np.stack([np.sin(theta), np.cos(theta)], axis=1)
    pole_c, pole_a = _segment(pivot, tip)
    track_z = -_CART_H / 2 - 0.03
    lim = CART_POLE_LIMIT
    lines = [
        (np.array([[-lim - 0.3, track_z], [lim + 0.3, track_z]]), _DARK, 3.0),
        (np.array([[-lim, track_z - 0.1], [-lim, track_z + 0.5]]), _RED, 3.0),
        (np.array([[lim, track_z - 0.1], [lim, track_z + 0.5]]), _RED, 3.0),
    ]
    parts = [
        Part("cart", "box", (_CART_W, _CART_H), color, pivot, np.zeros_like(x)),
        Part("pole", "box", (CART_POLE_POLE_LENGTH, 0.06), (200, 140, 60), pole_c, pole_a),
    ]
    return Drawing(parts, lines, trail=tip, extent=(-lim - 0.3, lim + 0.3, track_z - 0.2, 1.2))


# ---- Acrobot ---------------------------------------------------------------------------------
ACROBOT_TARGET_HEIGHT = Acrobot.link_length_1 + Acrobot.link_length_2  # m above the pivot: the handstand's foot target


def acrobot_drawing(states: np.ndarray, color: RGB) -> Drawing:
    """Acrobot from ``(K+1, 4)`` states (θ1, θ2, θ̇1, θ̇2), θ1 = 0 hanging down, θ2 relative.

    Pivot at the origin; elbow = (sin θ1, −cos θ1); foot = elbow + (sin(θ1+θ2), −cos(θ1+θ2))
    (links of 1 m). The dashed target line is at z = 2, the foot's goal.
    """
    s = _check(states, 4, "acrobot")
    t1, t12 = s[:, 0], s[:, 0] + s[:, 1]
    pivot = np.zeros((len(s), 2))
    elbow = np.stack([np.sin(t1), -np.cos(t1)], axis=1)
    foot = elbow + np.stack([np.sin(t12), -np.cos(t12)], axis=1)
    c1, a1 = _segment(pivot, elbow)
    c2, a2 = _segment(elbow, foot)
    h = ACROBOT_TARGET_HEIGHT
    dashes = [np.array([[u, h], [u + 0.15, h]]) for u in np.arange(-2.2, 2.2, 0.3)]
    lines = [(d, _GREEN, 3.0) for d in dashes]
    parts = [
        Part("link1", "box", (1.0, 0.08), color, c1, a1),
        Part("link2", "box", (1.0, 0.08), (200, 140, 60), c2, a2),
        Part("elbow", "sphere", (0.07, 0.07), _DARK, elbow, np.zeros(len(s))),
        Part("pivot", "sphere", (0.09, 0.09), _DARK, pivot, np.zeros(len(s))),
        Part("foot", "sphere", (0.07, 0.07), _RED, foot, np.zeros(len(s))),
    ]
    return Drawing(parts, lines, [("target", (1.85, h + 0.15))], trail=foot,
                   extent=(-2.2, 2.2, -2.2, 2.3))


# ---- Mountain Car ----------------------------------------------------------------------------
MOUNTAIN_CAR_RANGE = (MountainCar.min_position, MountainCar.max_position)
MOUNTAIN_CAR_GOAL = MountainCar.goal_position
_CAR_L, _CAR_H = 0.26, 0.12


def mountain_car_height(x: np.ndarray) -> np.ndarray:
    """The hill y = sin(3x) whose slope the dynamics' gravity term −0.0025 cos(3x) follows."""
    return np.sin(3.0 * x)


def mountain_car_drawing(states: np.ndarray, color: RGB) -> Drawing:
    """Mountain Car from ``(K+1, 2)`` states (x, v) on the hill y = sin(3x), x ∈ [−1.2, 0.6].

    The car's bottom touches the hill at (x, sin 3x); it is tilted with the slope, angle
    atan(3 cos 3x), so its centre is that point plus half its height along the surface normal.
    """
    s = _check(states, 2, "mountain_car")
    x = s[:, 0]
    tilt = np.arctan(3.0 * np.cos(3.0 * x))
    ground = np.stack([x, mountain_car_height(x)], axis=1)
    normal = np.stack([-np.sin(tilt), np.cos(tilt)], axis=1)
    centre = ground + (_CAR_H / 2) * normal
    lo, hi = MOUNTAIN_CAR_RANGE
    xs = np.linspace(lo, hi, 120)
    hill = np.stack([xs, mountain_car_height(xs)], axis=1)
    g = MOUNTAIN_CAR_GOAL
    gz = float(mountain_car_height(np.array(g)))
    lines = [
        (hill, _DARK, 3.0),
        (np.array([[g, gz], [g, gz + 0.35]]), _DARK, 2.0),
        (np.array([[g, gz + 0.35], [g + 0.12, gz + 0.30], [g, gz + 0.25]]), _GREEN, 4.0),
    ]
    parts = [Part("car", "box", (_CAR_L, _CAR_H), color, centre, tilt)]
    return Drawing(parts, lines, [("goal", (g - 0.05, gz + 0.5))], trail=centre,
                   extent=(lo - 0.05, hi + 0.05, -1.1, 1.45))


# ---- Bicycle ---------------------------------------------------------------------------------
BICYCLE_FALL_ANGLE = Bicycle.fall_angle  # rad, |ω| beyond this is a fall
#: how a fallen bicycle is drawn: lying almost flat (the stored lean stops at the fall angle,
#: a mere 12°, since a fall ends the run)
BICYCLE_FALLEN_LEAN = np.deg2rad(80.0)
_BIKE_H = Bicycle.h  # m, height of the centre of mass (Randløv & Alstrøm)
_BIKE_L = Bicycle.wheelbase  # m
_TOP_VIEW_U = 1.6  # m, where the top view sits to the right of the rear view
_BIKE_FALL_LINE = 1.05  # m, length of the fall-angle marks


def bicycle_drawing(states: np.ndarray, color: RGB) -> Drawing:
    """Bicycle from ``(K+1, 5)`` states (ω, ω̇, θ, θ̇, ψ): two views side by side.

    - Rear view (left, at u = 0): the bike is a bar from the ground contact (0, 0) to the centre
      of mass at height h = 0.94 m, leaning by ω: top at (h sin ω, h cos ω). Red lines mark the
      fall angle ±π/15. Once |ω| passes it the run has ended in a fall, and the bike is drawn
      lying on its side (lean ±80°), so that a fall cannot be missed.
    - Top view (right, at u = 1.6, forward = up): the frame is fixed, the front wheel is turned by
      the handlebar angle θ (θ > 0 turns left, counter-clockwise) about the head at the frame's
      front end. The heading ψ is not drawn (it changes little within a query).
    """
    s = _check(states, 5, "bicycle")
    omega, theta = s[:, 0], s[:, 2]
    omega = np.where(np.abs(omega) > BICYCLE_FALL_ANGLE, np.sign(omega) * BICYCLE_FALLEN_LEAN, omega)
    n = len(s)
    base = np.zeros((n, 2))
    top = _BIKE_H * np.stack([np.sin(omega), np.cos(omega)], axis=1)
    bar_c, bar_a = _segment(base, top)
    u0 = _TOP_VIEW_U
    rear_hub = np.tile([u0, 0.0], (n, 1))
    head = np.tile([u0, _BIKE_L], (n, 1))
    wheel_r = Bicycle.tyre_radius  # m: wheels drawn as boxes of length 2R
    # the front wheel points forward (+z, angle π/2) turned by θ
    front_a = np.pi / 2 + theta
    f = _BIKE_FALL_LINE
    lines = [
        (np.array([[-0.9, 0.0], [0.9, 0.0]]), _DARK, 3.0),
        (np.array([[0.0, 0.0], [f * np.sin(BICYCLE_FALL_ANGLE), f * np.cos(BICYCLE_FALL_ANGLE)]]),
         _RED, 2.0),
        (np.array([[0.0, 0.0], [-f * np.sin(BICYCLE_FALL_ANGLE), f * np.cos(BICYCLE_FALL_ANGLE)]]),
         _RED, 2.0),
        (np.array([[0.0, 0.0], [0.0, f]]), _GREY, 1.0),
    ]
    parts = [
        Part("lean", "box", (_BIKE_H, 0.07), color, bar_c, bar_a),
        Part("rider", "sphere", (0.1, 0.1), color, top, np.zeros(n)),
        Part("frame", "box", (_BIKE_L, 0.05), _DARK, (rear_hub + head) / 2, np.full(n, np.pi / 2)),
        Part("rear_wheel", "box", (2 * wheel_r, 0.12), _GREY, rear_hub, np.full(n, np.pi / 2)),
        Part("front_wheel", "box", (2 * wheel_r, 0.12), _GREY, head, front_a),
        Part("handlebar", "box", (0.7, 0.05), color, head, front_a + np.pi / 2),
    ]
    labels = [("rear view: lean ω", (-0.45, -0.12)), ("top view: handlebar θ", (u0 - 0.5, -0.42))]
    return Drawing(parts, lines, labels, trail=top, extent=(-0.95, u0 + 0.7, -0.6, 1.6))


_BUILDERS: dict[str, Callable[[np.ndarray, RGB], Drawing]] = {
    "mountain_car": mountain_car_drawing,
    "cart_pole": cart_pole_drawing,
    "cart_pole_pymunk": cart_pole_drawing,
    "acrobot": acrobot_drawing,
    "acrobot_pymunk": acrobot_drawing,
    "bicycle": bicycle_drawing,
}


def state_plane_drawing(domain: Domain, states: np.ndarray, color: RGB) -> Drawing:
    """The drawing of a domain that has none of its own (a plugin's, ``docs/domains.md``): a
    dot at the first two state variables, each divided by ``domain.state_scale`` (the second
    is 0 for a one-dimensional state), with its trail and the axes named."""
    s = _check(states, domain.state_dim, domain.name)
    scale = np.asarray(domain.state_scale, dtype=np.float64)
    u = s[:, 0] / scale[0]
    z = s[:, 1] / scale[1] if domain.state_dim > 1 else np.zeros(len(s))
    pos = np.stack([u, z], axis=1)
    lo_u, hi_u = min(-1.0, u.min()) - 0.2, max(1.0, u.max()) + 0.2
    lo_z, hi_z = min(-1.0, z.min()) - 0.2, max(1.0, z.max()) + 0.2
    names = domain.state_names
    lines = [(np.array([[lo_u, 0.0], [hi_u, 0.0]]), _GREY, 1.0),
             (np.array([[0.0, lo_z], [0.0, hi_z]]), _GREY, 1.0)]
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
    """The :class:`Drawing` of ``states (K+1, S)`` in ``domain``: a built-in domain's own, a
    plugin domain's ``replay_drawing(states, color)`` if it has one, the environment's own
    pictures for a domain with ``render_frames(states)`` (Gymnasium's), else
    :func:`state_plane_drawing`; ``ValueError`` for an unknown domain."""
    build = _BUILDERS.get(domain)
    if build is not None:
        return build(states, color)
    from app.domains import check_domain, get_domain

    check_domain(domain)
    d = get_domain(domain)
    own = getattr(d, "replay_drawing", None)
    if own is not None:
        return own(states, color)
    frames = getattr(d, "render_frames", None)
    if frames is not None:
        return frames_drawing(frames(_check(states, d.state_dim, d.name)), color)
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
