"""Conservative sphere approximations of robot links, for smooth collision avoidance in NLPs.

:func:`fit_link_spheres` covers the collision geometry of each moving link with a few spheres,
expressed in the link's body frame (``"panda_link5"``, ``"panda_hand"``, ``"panda_leftfinger"``).
Sphere-sphere distances ``|c_i - c_j| - r_i - r_j`` are smooth in the configuration, so the NLP
can constrain them directly (CasADi), whereas mesh distances are not.

Construction (per link)
    1. *Points.* Every collision geometry attached to the link is expressed in the link frame
       (``frame.placement^-1 * geometry.placement``): mesh vertices for meshes
       (``coal.BVHModel``), the 8 corners for ``coal.Box``, and the 8 corners of the local AABB
       for any other coal shape (conservative).
    2. *Hull.* The convex hull ``H`` of all these points (scipy/Qhull) contains every geometry
       of the link (each is the convex hull of its points, or lies inside its AABB).
    3. *Slabs.* ``H`` is cut along an axis ``u`` into ``per_link`` consecutive slabs
       ``a_i <= u . x <= a_{i+1}``. Each piece ``H ∩ slab`` is a convex polytope whose vertices
       are the hull vertices inside the slab and the crossings of hull edges with the two cut
       planes; both are computed exactly.
    4. *Spheres.* Each piece gets the minimal enclosing ball of its vertices (SLSQP), radius
       ``max distance to the piece's vertices + margin``. A ball containing a polytope's
       vertices contains the polytope, the pieces tile ``H``, so **the union of the spheres
       contains H, hence every collision geometry of the link, with ``margin`` to spare at
       the vertices** (this is a guarantee of the construction, not a sampled property).
    5. *Tightness.* The axis (one of the three principal axes of ``H``'s vertices) and the
       cut positions minimise the total sphere volume ``sum r_i^3``: a dynamic programme over
       a grid of cut positions, then a Nelder-Mead refinement of the cuts.

Sphere count
    Every link gets exactly ``per_link`` spheres (the slabs are never empty: each cut lies
    strictly inside ``H``'s extent along ``u``); tiny links are not merged. A link whose hull
    is degenerate (flat or a single point) is handled the same way (Qhull's joggle option).

Results are cached per argument tuple (:func:`functools.lru_cache`); the returned arrays are
read-only, and each call returns a fresh list.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, QhullError

from lgpforce.robots import load_arm_with_geometry

__all__ = [
    "LinkSpheres",
    "fit_link_spheres",
    "link_hull_volume",
    "link_points",
    "sphere_placements",
]

#: Interior cut positions tried per axis by the dynamic programme (before refinement).
_GRID = 10


@dataclass(frozen=True)
class LinkSpheres:
    """Spheres covering one link's collision geometry.

    ``frame`` is the Pinocchio frame (the link's body frame) in which the ``centres`` (k, 3)
    are expressed; ``radii`` (k,) are in metres. Both arrays are read-only.
    """

    frame: str
    centres: np.ndarray
    radii: np.ndarray

    def __len__(self) -> int:
        return len(self.radii)

    def volume(self) -> float:
        """Sum of the sphere volumes [m^3] (overlaps counted twice)."""
        return float(4.0 / 3.0 * math.pi * np.sum(self.radii**3))


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def _shape_points(shape: coal.CollisionGeometry) -> np.ndarray:
    """Points whose convex hull contains the shape, in the shape's own frame."""
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    if isinstance(shape, coal.BVHModelBase):
        return np.asarray(shape.vertices(), dtype=float).reshape(-1, 3)
    if isinstance(shape, coal.Box):
        return corners * np.asarray(shape.halfSide, dtype=float)
    shape.computeLocalAABB()
    lo = np.asarray(shape.aabb_local.min_, dtype=float)
    hi = np.asarray(shape.aabb_local.max_, dtype=float)
    return (lo + hi) / 2 + corners * (hi - lo) / 2


def _key(model: str | os.PathLike[str]) -> str:
    return model if isinstance(model, str) else os.fspath(model)


@functools.lru_cache(maxsize=8)
def _link_points(model: str, finger_opening: float) -> tuple[tuple[str, np.ndarray, bool], ...]:
    """(frame name, points in that frame, moves) per link that has collision geometry."""
    pmodel, gmodel, _visual = load_arm_with_geometry(model, finger_opening)
    groups: dict[str, list[np.ndarray]] = {}
    moving: dict[str, bool] = {}
    for go in gmodel.geometryObjects:
        frame = pmodel.frames[go.parentFrame]
        if frame.parentJoint != go.parentJoint:
            raise ValueError(
                f"geometry {go.name!r}: parent frame {frame.name!r} is on joint "
                f"{frame.parentJoint}, the geometry on joint {go.parentJoint}"
            )
        link_M_geom = frame.placement.actInv(go.placement)
        pts = _shape_points(go.geometry)
        pts = pts @ link_M_geom.rotation.T + link_M_geom.translation
        groups.setdefault(frame.name, []).append(pts)
        moving[frame.name] = go.parentJoint != 0
    return tuple((name, _readonly(np.vstack(p)), moving[name]) for name, p in groups.items())


def link_points(model: str | os.PathLike[str] = "panda",
                finger_opening: float = 0.04) -> dict[str, np.ndarray]:
    """Collision-geometry points of every link (static ones included), in the link frame.

    Mesh vertices, box corners, or AABB corners of other shapes (see the module docstring);
    the arrays are read-only.
    """
    return {name: pts for name, pts, _ in _link_points(_key(model), float(finger_opening))}


class _Hull:
    """Convex hull of a point set: vertices, edges and volume."""

    def __init__(self, points: np.ndarray):
        try:
            hull = ConvexHull(points)
        except QhullError:
            hull = ConvexHull(points, qhull_options="QJ")
        self.volume = float(hull.volume)
        idx = np.unique(hull.simplices)
        remap = np.full(len(points), -1)
        remap[idx] = np.arange(len(idx))
        self.vertices = np.asarray(points[idx], dtype=float)
        s = remap[hull.simplices]
        edges = np.vstack([s[:, [0, 1]], s[:, [1, 2]], s[:, [0, 2]]])
        self.edges = np.unique(np.sort(edges, axis=1), axis=0)

    def piece(self, t: np.ndarray, a: float, b: float) -> np.ndarray:
        """Vertices of the hull clipped to ``a <= u . x <= b`` (``t = vertices @ u``)."""
        parts = [self.vertices[(t >= a) & (t <= b)]]
        p, q = self.edges[:, 0], self.edges[:, 1]
        for level in (a, b):
            cross = (t[p] - level) * (t[q] - level) < 0.0
            tp, tq = t[p[cross]], t[q[cross]]
            w = ((level - tp) / (tq - tp))[:, None]
            parts.append(self.vertices[p[cross]] * (1.0 - w) + self.vertices[q[cross]] * w)
        return np.vstack(parts)


def _min_ball(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Minimal enclosing ball (SLSQP; the radius is exact for the returned centre)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    c0 = (lo + hi) / 2
    r0 = float(np.sqrt(((points - c0) ** 2).sum(axis=1).max()))
    if len(points) > 1 and r0 > 1e-12:
        scale = r0
        P = (points - c0) / scale

        def cons(x: np.ndarray) -> np.ndarray:
            return x[3] - ((P - x[:3]) ** 2).sum(axis=1)

        def cons_jac(x: np.ndarray) -> np.ndarray:
            return np.column_stack([2.0 * (P - x[:3]), np.ones(len(P))])

        res = minimize(lambda x: x[3], np.array([0.0, 0.0, 0.0, 1.0]),
                       jac=lambda x: np.array([0.0, 0.0, 0.0, 1.0]),
                       constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                       method="SLSQP", options={"ftol": 1e-10, "maxiter": 100})
        c = c0 + scale * res.x[:3]
        r = float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))
        if np.all(np.isfinite(c)) and r < r0:
            return c, r
    return c0, r0


def _fit_axis(hull: _Hull, u: np.ndarray, k: int, margin: float
              ) -> tuple[float, list[tuple[np.ndarray, float]]]:
    """Best ``k`` slabs along ``u``: (cost sum (r + margin)^3, [(centre, radius)])."""
    t = hull.vertices @ u
    tmin, tmax = float(t.min()), float(t.max())
    span = tmax - tmin

    def balls(cuts: Sequence[float]) -> list[tuple[np.ndarray, float]]:
        levels = [tmin, *cuts, tmax]
        return [_min_ball(hull.piece(t, levels[i], levels[i + 1])) for i in range(k)]

    def cost(bs: list[tuple[np.ndarray, float]]) -> float:
        return sum((r + margin) ** 3 for _, r in bs)

    if k == 1 or span <= 1e-9:
        bs = balls(np.linspace(tmin, tmax, k + 1)[1:-1])
        return cost(bs), bs

    # Dynamic programme over grid levels: best[j][m] = cheapest m slabs covering [tmin, g_j].
    grid = np.linspace(tmin, tmax, max(_GRID, k - 1) + 2)
    n = len(grid)
    slab = {(i, j): (_min_ball(hull.piece(t, grid[i], grid[j]))[1] + margin) ** 3
            for i in range(n) for j in range(i + 1, n)}
    best = np.full((n, k + 1), np.inf)
    arg = np.zeros((n, k + 1), dtype=int)
    best[0, 0] = 0.0
    for m in range(1, k + 1):
        for j in range(1, n):
            for i in range(j):
                v = best[i, m - 1] + slab[i, j]
                if v < best[j, m]:
                    best[j, m], arg[j, m] = v, i
    cuts_idx, j = [], n - 1
    for m in range(k, 0, -1):
        j = arg[j, m]
        cuts_idx.append(j)
    cuts = grid[sorted(cuts_idx)[1:]]

    # Refine the cuts continuously (kept ordered and strictly inside the extent).
    def objective(x: np.ndarray) -> float:
        c = np.sort(np.clip(x, 0.0, 1.0)) * span + tmin
        return cost(balls(c))

    res = minimize(objective, (cuts - tmin) / span, method="Nelder-Mead",
                   options={"xatol": 1e-4, "fatol": 1e-12, "maxiter": 60 * (k - 1)})
    x = res.x if res.fun < objective((cuts - tmin) / span) else (cuts - tmin) / span
    bs = balls(np.sort(np.clip(x, 0.0, 1.0)) * span + tmin)
    return cost(bs), bs


def _fit_points(points: np.ndarray, k: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
    hull = _Hull(points)
    centred = hull.vertices - hull.vertices.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    best: tuple[float, list[tuple[np.ndarray, float]]] | None = None
    for axis in vecs.T[::-1]:  # principal axis first
        fit = _fit_axis(hull, axis, k, margin)
        if best is None or fit[0] < best[0] - 1e-15:
            best = fit
    assert best is not None
    centres = np.array([c for c, _ in best[1]])
    radii = np.array([r for _, r in best[1]]) + margin
    # The radius is the exact max distance to the piece vertices (+ margin); re-check every
    # original point against the union so that rounding can never leave one out.
    d = np.linalg.norm(points[:, None, :] - centres[None], axis=2) - radii
    worst = d.min(axis=1).max()
    if worst > -margin:
        radii = radii + max(worst + margin, 0.0) + 1e-12
    return centres, radii


@functools.lru_cache(maxsize=32)
def _fit_cached(model: str, finger_opening: float, per_link: int, margin: float,
                links: tuple[str, ...] | None) -> tuple[LinkSpheres, ...]:
    entries = _link_points(model, finger_opening)
    known = {name: (pts, moves) for name, pts, moves in entries}
    if links is None:
        names = [name for name, _, moves in entries if moves]
    else:
        unknown = [n for n in links if n not in known]
        if unknown:
            raise ValueError(f"links {unknown} have no collision geometry in robot model "
                             f"{model!r}: expected some of {sorted(known)}")
        names = list(dict.fromkeys(links))
    out = []
    for name in names:
        centres, radii = _fit_points(known[name][0], per_link, margin)
        out.append(LinkSpheres(name, _readonly(centres), _readonly(radii)))
    return tuple(out)


def fit_link_spheres(model: str | os.PathLike[str] = "panda", finger_opening: float = 0.04,
                     per_link: int = 3, margin: float = 0.005,
                     links: Sequence[str] | None = None) -> list[LinkSpheres]:
    """Cover each link's collision geometry with ``per_link`` spheres (in its body frame).

    ``model`` and ``finger_opening`` are as in :func:`lgpforce.robots.load_arm_with_geometry`.
    ``margin`` [m] (>= 0) is added to every radius. ``links`` are frame names; by default every
    moving link that has collision geometry, in the collision model's order (for the Panda
    ``panda_link1`` ... ``panda_link7``, ``panda_hand``, ``panda_leftfinger``,
    ``panda_rightfinger``; the static ``panda_link0`` only on request). The union of a link's
    spheres contains the convex hull of its collision geometry (see the module docstring).
    """
    if isinstance(per_link, bool) or not isinstance(per_link, int | np.integer) or per_link < 1:
        raise ValueError(f"per_link must be an integer >= 1, got {per_link!r}")
    if not (isinstance(margin, int | float | np.floating | np.integer)
            and math.isfinite(margin) and margin >= 0.0):
        raise ValueError(f"margin must be a finite number >= 0 [m], got {margin!r}")
    if isinstance(links, str):
        links = [links]
    key = None if links is None else tuple(str(n) for n in links)
    return list(_fit_cached(_key(model), float(finger_opening), int(per_link), float(margin),
                            key))


def link_hull_volume(model: str | os.PathLike[str] = "panda", finger_opening: float = 0.04,
                     link: str = "panda_link1") -> float:
    """Volume [m^3] of the convex hull of a link's collision geometry (see :func:`link_points`)."""
    points = link_points(model, finger_opening)
    if link not in points:
        raise ValueError(f"link {link!r} has no collision geometry: expected one of "
                         f"{sorted(points)}")
    return _Hull(np.asarray(points[link])).volume


def sphere_placements(model: pin.Model, data: pin.Data, spheres: Sequence[LinkSpheres]
                      ) -> tuple[np.ndarray, np.ndarray]:
    """World centres (n, 3) and radii (n,) of all spheres, from ``data.oMf``.

    ``data.oMf`` must be up to date (:func:`pinocchio.framesForwardKinematics` or
    :func:`pinocchio.updateFramePlacements` after forward kinematics).
    """
    centres, radii = [], []
    for ls in spheres:
        oMf = data.oMf[model.getFrameId(ls.frame)]
        centres.append(ls.centres @ oMf.rotation.T + oMf.translation)
        radii.append(ls.radii)
    if not centres:
        return np.zeros((0, 3)), np.zeros(0)
    return np.vstack(centres), np.concatenate(radii)
