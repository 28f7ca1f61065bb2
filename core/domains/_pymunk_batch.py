"""Moving a batch of rigid-body states in and out of one pymunk Space (pymunk 7 batch API).

Shared by the pymunk-built domains (:mod:`core.domains.cart_pole_pymunk`,
:mod:`core.domains.acrobot_pymunk`). A :class:`BatchSpace` lives inside ONE ``step()`` call:
it is built from scratch each call, so that the step is a pure function of its inputs. Reusing
a Space between calls is not possible without hidden state: every Chipmunk joint keeps the
impulse it accumulated in the last step (``jAcc``) and warm-starts the next step with it, and
pymunk offers no way to reset that accumulator short of making a new joint.

Pitfalls handled here (see /work/shared/DOMAINS.md):

- the batch API walks the Space's *native* body order, which includes the static body once a
  joint uses it; rows are therefore mapped to bodies by body id, never assumed;
- the setter writes each record's fields in packing order (angle before position), so a body
  whose centre of gravity is off its origin is placed correctly; our bodies keep their centre of
  gravity at the origin anyway, so the position written is the centre of mass.
- bodies have no shapes: systems overlap in space, and shapes would cost O(N²) in the broad phase.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pymunk
import pymunk.batch as pb

__all__ = ["BatchSpace", "KINEMATICS"]

F = pb.BodyFields
#: the fields that fully describe a rigid body's kinematic state
KINEMATICS = F.ANGLE | F.POSITION | F.VELOCITY | F.ANGULAR_VELOCITY


class BatchSpace:
    """One Space holding ``n`` systems of ``len(groups)`` bodies each, with batched state I/O.

    ``groups[k]`` is the list of the n bodies playing role k (e.g. all carts), in system order;
    ``ground`` is the one static body that every system's joints attach to. The bodies and
    ``constraints`` are added to a fresh :class:`pymunk.Space` with ``iterations`` solver passes.
    """

    def __init__(
        self,
        groups: Sequence[Sequence[pymunk.Body]],
        ground: pymunk.Body,
        constraints: Sequence[pymunk.Constraint],
        gravity: tuple[float, float],
        iterations: int,
    ) -> None:
        self.space = pymunk.Space()
        self.space.gravity = gravity
        self.space.iterations = iterations
        self.n = len(groups[0])
        self.space.add(ground, *(b for g in groups for b in g), *constraints)

        buf = pb.Buffer()
        pb.get_space_bodies(self.space, F.BODY_ID, buf)
        native_ids = np.frombuffer(buf.int_buf(), dtype=np.uintp).copy()
        self.n_rows = len(native_ids)
        if self.n_rows != len(groups) * self.n + 1:
            # k bodies per system plus the ground
            raise RuntimeError(
                f"pymunk batch API returned {self.n_rows} body rows, expected "
                f"{len(groups) * self.n + 1}; pymunk's batch layout has changed"
            )
        order = np.argsort(native_ids)
        ids = np.array([[b.id for b in g] for g in groups], dtype=np.uintp)  # (k, n)
        pos = np.searchsorted(native_ids, ids, sorter=order)
        #: ``(k, n)`` int: native row of body role k of system i
        self.rows = order[pos]
        if not np.array_equal(native_ids[self.rows], ids):
            raise RuntimeError("pymunk batch API did not list every body of the batch")
        self._layouts = {f: pb.get_body_layout(f) for f in (KINEMATICS, F.FORCE, F.TORQUE)}

    def _records(self, fields: pb.BodyFields, values: dict[pb.BodyFields, np.ndarray]) -> np.ndarray:
        """Pack ``values[field]``, each ``(k, n, size)``, into ``(n_rows, stride)`` records."""
        layout = self._layouts[fields]
        rec = np.zeros((self.n_rows, layout.float_stride))
        for field, v in values.items():
            off, size = layout[field]
            rec[self.rows, off : off + size] = v.reshape(*self.rows.shape, size)
        return rec

    def _write(self, fields: pb.BodyFields, rec: np.ndarray) -> None:
        buf = pb.Buffer()
        buf.set_float_buf(np.ascontiguousarray(rec).ravel())
        pb.set_space_bodies(self.space, fields, buf)

    def set_kinematics(
        self, angle: np.ndarray, position: np.ndarray, velocity: np.ndarray, angular_velocity: np.ndarray
    ) -> None:
        """Set every body's state. ``angle, angular_velocity (k, n)``; ``position, velocity (k, n, 2)``.

        Positions and velocities are those of each body's centre of mass. The static body's row is
        written with zeros, which is its own state (at the origin, at rest).
        """
        rec = self._records(
            KINEMATICS,
            {
                F.ANGLE: angle,
                F.POSITION: position,
                F.VELOCITY: velocity,
                F.ANGULAR_VELOCITY: angular_velocity,
            },
        )
        self._write(KINEMATICS, rec)

    def set_forces(self, force: np.ndarray) -> None:
        """Force on each body's centre of mass for the next ``space.step``: ``(k, n, 2)`` N.

        Chipmunk clears forces after every step, so this is called before each sub-step.
        """
        self._write(F.FORCE, self._records(F.FORCE, {F.FORCE: force}))

    def set_torques(self, torque: np.ndarray) -> None:
        """Torque on each body for the next ``space.step``: ``(k, n)`` N·m (cleared after it)."""
        self._write(F.TORQUE, self._records(F.TORQUE, {F.TORQUE: torque}))

    def get_kinematics(self) -> dict[pb.BodyFields, np.ndarray]:
        """Every body's state: ``{ANGLE: (k, n), POSITION: (k, n, 2), VELOCITY: (k, n, 2),
        ANGULAR_VELOCITY: (k, n)}``, in the roles and system order given at construction."""
        buf = pb.Buffer()
        pb.get_space_bodies(self.space, KINEMATICS, buf)
        layout = self._layouts[KINEMATICS]
        rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(self.n_rows, -1)
        out = {}
        for field in (F.ANGLE, F.POSITION, F.VELOCITY, F.ANGULAR_VELOCITY):
            off, size = layout[field]
            v = rec[self.rows, off : off + size]
            out[field] = v[..., 0] if size == 1 else v.copy()
        return out

    def step(self, dt: float) -> None:
        self.space.step(dt)
