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

    def pose(self, params: Any) -> tuple[Any, Any]:
        """Pose (R, p) of the grasp frame in the object frame (numpy or CasADi)."""
        symbolic = isinstance(params, ca.SX | ca.MX)
        p = [params[i] for i in range(len(self.names))]
        cat = (lambda *xs: ca.vertcat(*xs)) if symbolic else (lambda *xs: np.array(xs, float))
        cos, sin = (ca.cos, ca.sin) if symbolic else (np.cos, np.sin)
        if isinstance(self.shape, Cylinder):
            yaw, s = p
            c, si = cos(yaw), sin(yaw)
            if self.family == "side":
                # approach from direction u = (c, s, 0) towards the axis; close along t.
                cols = [cat(0.0, 0.0, 1.0), cat(-si, c, 0.0), cat(-c, -si, 0.0)]
                pos = cat(0.0, 0.0, s)
            else:
                cols = [cat(-c, -si, 0.0), cat(-si, c, 0.0), cat(0.0, 0.0, -1.0)]
                pos = cat(0.0, 0.0, self.shape.height - s)
        else:
            height = self.shape.size[2]
            if self.family == "top":
                x, depth = p
                cols = [cat(-1.0, 0.0, 0.0), cat(0.0, 1.0, 0.0), cat(0.0, 0.0, -1.0)]
                pos = cat(x, 0.0, height - depth)
            else:
                (x,) = p
                cols = [cat(1.0, 0.0, 0.0), cat(0.0, 0.0, 1.0), cat(0.0, -1.0, 0.0)]
                pos = cat(x, 0.0, 0.5 * height)
        R = ca.horzcat(*cols) if symbolic else np.column_stack(cols)
        return R, pos

    def poses(self, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose` of every row of ``params`` (k x parameters, numeric) at once: the
        rotations (k, 3, 3) and positions (k, 3), the same values."""
        P = np.asarray(params, float).reshape(-1, len(self.names))
        k = len(P)
        zero, one = np.zeros(k), np.ones(k)
        if isinstance(self.shape, Cylinder):
            yaw, s = P[:, 0], P[:, 1]
            c, si = np.cos(yaw), np.sin(yaw)
            if self.family == "side":
                cols = [(zero, zero, one), (-si, c, zero), (-c, -si, zero)]
                pos = (zero, zero, s)
            else:
                cols = [(-c, -si, zero), (-si, c, zero), (zero, zero, -one)]
                pos = (zero, zero, self.shape.height - s)
        else:
            height = self.shape.size[2]
            if self.family == "top":
                x, depth = P[:, 0], P[:, 1]
                cols = [(-one, zero, zero), (zero, one, zero), (zero, zero, -one)]
                pos = (x, zero, height - depth)
            else:
                x = P[:, 0]
                cols = [(one, zero, zero), (zero, zero, one), (zero, -one, zero)]
                pos = (x, zero, 0.5 * height * one)
        R = np.stack([np.stack(col, axis=-1) for col in cols], axis=-1)
        return R, np.stack(pos, axis=-1)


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
