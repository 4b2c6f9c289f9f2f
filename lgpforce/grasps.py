"""Grasp families: where the hand's grasp frame sits on an object, as a function of parameters.

The grasp frame is the Panda's ``panda_hand_tcp`` (between the fingertip pads): z is the
approach direction (out of the palm), y the closing direction of the fingers (the contact
normal of the two pads), x = y cross z. A grasp family maps a few continuous parameters
(rotation about the object's axis, position along it) to the pose of that frame in the
object frame; the family itself (``side`` or ``top``) is a discrete argument of the action.

| shape    | family | parameters                  | hand                                    |
| -------- | ------ | --------------------------- | --------------------------------------- |
| cylinder | side   | yaw about the axis, height  | horizontal, fingers close across it     |
| cylinder | top    | yaw about the axis, depth   | pointing down, fingers close across it  |
| box      | top    | position along x, depth     | pointing down, fingers close along y    |
| box      | side   | position along x            | horizontal from +y, fingers close along z |

For tools the position along x (or the height for an upright tool) is limited to the handle.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from lgpforce.problem import Box, Cylinder, Object
from lgpforce.tracing import traced

PAD_MARGIN = 0.012  # m: the pad centre stays this far inside an edge or handle end
TOP_DEPTH = 0.04  # m: a top grasp reaches at most this deep below the top face


class GraspError(ValueError):
    """A grasp family that cannot be used on an object (too wide, wrong shape)."""


@dataclass(frozen=True)
class GraspFamily:
    """A grasp family on one object: parameter names, bounds, and the pose map."""

    object: str
    family: str
    names: tuple[str, ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    shape: Cylinder | Box
    handle_axis: str | None

    def initial(self) -> np.ndarray:
        """A central parameter value (the midpoint; yaw 0)."""
        return np.array([0.0 if n == "yaw" else 0.5 * (lo + hi)
                         for n, lo, hi in zip(self.names, self.lower, self.upper, strict=True)])

    def max_offset(self) -> float:
        """The largest distance of the grasp frame's origin from the object frame's origin
        over the parameter box: the position is affine in the parameters other than the yaw
        and does not depend on the yaw, so the largest is at a corner of the box."""
        corners = itertools.product(*zip(self.lower, self.upper, strict=True))
        return max(float(np.linalg.norm(self.pose(np.array(c, float))[1])) for c in corners)

    @property
    def trace_key(self) -> tuple:
        """What :meth:`pose` depends on besides its parameters (its traces are keyed by it)."""
        shape = self.shape
        dims = (shape.radius, shape.height) if isinstance(shape, Cylinder) else tuple(shape.size)
        return (self.family, type(shape).__name__, dims, len(self.names))

    @traced
    def pose(self, params: Any) -> tuple[Any, Any]:
        """Pose (R, p) of the grasp frame in the object frame (numpy or CasADi)."""
        symbolic = isinstance(params, ca.SX | ca.MX)
        p = [params[i] for i in range(len(self.names))]
        cat = (lambda *xs: ca.vertcat(*xs)) if symbolic else (lambda *xs: np.array(xs, float))
        cols, pos = self._frame(p, *((ca.cos, ca.sin) if symbolic else (np.cos, np.sin)))
        cols = [cat(*col) for col in cols]
        R = ca.horzcat(*cols) if symbolic else np.column_stack(cols)
        return R, cat(*pos)

    def poses(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose` of every row of ``params`` (k x parameters, numeric) at once: the
        rotations (k, 3, 3) and positions (k, 3), the same values."""
        P = np.asarray(params, float).reshape(-1, len(self.names))
        cols, pos = self._frame([P[:, i] for i in range(P.shape[1])], np.cos, np.sin)

        def stacked(entries: tuple) -> np.ndarray:  # (k, 3): constants repeated
            return np.stack([np.broadcast_to(np.asarray(e, float), (len(P),)) for e in entries],
                            axis=-1)

        return np.stack([stacked(col) for col in cols], axis=-1), stacked(pos)

    def _frame(self, p: list, cos: Any, sin: Any) -> tuple[list[tuple], tuple]:
        """The grasp frame's rotation columns and position in the object frame, entry by
        entry (constants, or expressions in the parameters ``p``: numbers, arrays of them or
        CasADi symbols, with ``cos`` and ``sin`` to match)."""
        if isinstance(self.shape, Cylinder):
            yaw, s = p
            c, si = cos(yaw), sin(yaw)
            if self.family == "side":
                # approach from direction u = (c, s, 0) towards the axis; close along t.
                return ([(0.0, 0.0, 1.0), (-si, c, 0.0), (-c, -si, 0.0)], (0.0, 0.0, s))
            return ([(-c, -si, 0.0), (-si, c, 0.0), (0.0, 0.0, -1.0)],
                    (0.0, 0.0, self.shape.height - s))
        height = self.shape.size[2]
        if self.family == "top":
            x, depth = p
            return ([(-1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, -1.0)],
                    (x, 0.0, height - depth))
        (x,) = p
        return ([(1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, -1.0, 0.0)], (x, 0.0, 0.5 * height))


def grasp_family(obj: Object, family: str, max_opening: float) -> GraspFamily:
    """The grasp family ``family`` on ``obj``; ``max_opening`` is the gripper's full width."""
    if family not in obj.grasps:
        allowed = ", ".join(obj.grasps) or "none"
        raise GraspError(f"{obj.name} cannot be grasped '{family}' (allowed: {allowed})")
    shape = obj.shape
    handle = obj.handle
    if isinstance(shape, Cylinder):
        if 2 * shape.radius > max_opening:
            raise GraspError(f"{obj.name} is {2 * shape.radius * 100:.1f} cm wide; the gripper "
                             f"opens {max_opening * 100:.1f} cm")
        if family == "side":
            lo, hi = PAD_MARGIN, shape.height - PAD_MARGIN
            if handle is not None and handle.axis == "z":
                lo, hi = handle.start + PAD_MARGIN, handle.end - PAD_MARGIN
            names, lower, upper = ("yaw", "height"), (-np.pi, lo), (np.pi, hi)
        else:
            reach = min(shape.height, TOP_DEPTH)
            names, lower, upper = ("yaw", "depth"), (-np.pi, 0.4 * reach), (np.pi, 0.6 * reach)
    else:
        sx, sy, sz = shape.size
        lo, hi = -sx / 2 + PAD_MARGIN, sx / 2 - PAD_MARGIN
        if handle is not None and handle.axis == "x":
            lo, hi = handle.start + PAD_MARGIN, handle.end - PAD_MARGIN
        if family == "top":
            if sy > max_opening:
                raise GraspError(f"{obj.name} is {sy * 100:.1f} cm wide; the gripper opens "
                                 f"{max_opening * 100:.1f} cm")
            reach = min(sz, TOP_DEPTH)
            names, lower, upper = ("x", "depth"), (lo, 0.4 * reach), (hi, 0.6 * reach)
        else:
            if sz > max_opening:
                raise GraspError(f"{obj.name} is {sz * 100:.1f} cm tall; the gripper opens "
                                 f"{max_opening * 100:.1f} cm")
            names, lower, upper = ("x",), (lo,), (hi,)
    if any(a > b for a, b in zip(lower, upper, strict=True)):
        raise GraspError(f"{obj.name} is too small for a '{family}' grasp")
    return GraspFamily(obj.name, family, names, lower, upper, shape,
                       handle.axis if handle else None)
