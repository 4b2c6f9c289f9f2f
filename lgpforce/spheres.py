"""Conservative sphere approximations of robot links, for smooth collision avoidance in NLPs.

:func:`fit_link_spheres` covers the collision geometry of each moving link with a few spheres,
expressed in the link's body frame (``"panda_link5"``, ``"panda_hand"``, ``"panda_leftfinger"``).
Sphere-sphere distances ``|c_i - c_j| - r_i - r_j`` are smooth in the configuration, so the NLP
can constrain them directly (CasADi), whereas mesh distances are not. Place the spheres with
:func:`sphere_placements` (or ``data.oMf[frame] * centre`` symbolically).

Construction (per link)
    1. *Points.* Every collision geometry attached to the link's frame is expressed in that
       frame (``frame.placement^-1 * geometry.placement``, both relative to the parent joint):
       the mesh vertices of a ``coal.BVHModel``, the 8 corners of a ``coal.Box`` (the Panda
       finger pads) and the 8 corners of the local AABB for any other coal shape
       (conservative). See :func:`link_points`.
    2. *Hull.* The convex hull ``H`` of all these points (Qhull) contains every geometry of the
       link. (The Panda collision meshes are convex, so ``H`` is exact for the arm links; for
       the fingers it is the hull of the four pad boxes.)
    3. *Partition.* ``H`` is tiled by ``per_link`` convex cells and each cell gets the minimal
       enclosing ball of its vertices (SLSQP; the radius is then recomputed exactly as the
       largest distance from the centre to the cell's vertices) plus ``margin``. A ball that
       contains a convex cell's vertices contains the cell, so **the union of a link's spheres
       contains H, hence the link's geometry, with at least ``margin`` to spare at the
       vertices**; this holds by construction, whatever the optimisation below finds. Cell
       vertices are computed exactly by clipping ``H`` with planes (hull vertices on the kept
       side plus the crossings of hull edges with the plane).
    4. *Tightness.* The cells minimise the total sphere volume ``sum (r_i + margin)^3``
       locally: first ``per_link`` consecutive slabs across the principal axis of ``H`` (or a
       secondary principal axis of similar extent), the cuts chosen by a dynamic programme over
       a grid of levels and refined by golden-section coordinate descent; then Lloyd
       iterations on the power diagram of the current spheres (cell ``i`` = the points whose
       power ``|x - c_i|^2 - r_i^2`` is smallest for sphere ``i``; each step re-fits every
       sphere to its cell, and the best cover seen is kept). Ratios ``sum of sphere volumes /
       hull volume`` for the Panda with 3 spheres: 2.4-3.6 per arm link and 5.8 per finger
       with the default 5 mm margin (1.99-2.75 and 2.7 without margin); the union of the
       spheres sticks out of the hull by at most 33-56 mm on the arm links, 15 mm on the
       fingers.

Sphere count
    Every link gets exactly ``per_link`` spheres: slabs are never empty, and a Lloyd step in
    which a sphere would lose its whole cell is not taken. Tiny links are not merged, but the
    optimiser may make a sphere small when it barely helps (the Panda ``link3``, ``link4`` and
    ``link6`` each get one of 9-17 mm, margin included); a link whose points are all one point
    gets ``per_link`` copies of one sphere.

Results are cached per argument tuple (:func:`functools.lru_cache`): the first call for the
Panda takes about 1.3 s (plus about 0.9 s to load the URDF and meshes if nothing loaded them
yet), later calls are free. The returned arrays are read-only and each call
returns a fresh list.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import os
import pathlib
from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from lgpforce.cache import cache_file, write_atomically
from lgpforce.robots import load_arm_with_collision, robot_urdf

__all__ = [
    "LinkSpheres",
    "fit_link_spheres",
    "link_hull_volume",
    "link_points",
    "sphere_placements",
]

#: Interior cut positions tried per axis by the dynamic programme (before refinement).
_GRID = 8

#: Golden-section steps per cut when refining the slab cuts.
_GOLDEN_STEPS = 8

#: Coordinate-descent sweeps over the cuts.
_SWEEPS = 1

#: A secondary principal axis is tried for the slabs when its extent is at least this
#: fraction of the principal axis extent.
_AXIS_EXTENT_RATIO = 0.75

#: Maximum number of power-diagram Lloyd iterations refining the slab cover.
_LLOYD_ITERATIONS = 20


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
    pmodel, gmodel = load_arm_with_collision(model, finger_opening)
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


class _Polytope:
    """A convex polytope as its vertices and a superset of its edges.

    Every listed edge is a segment inside the polytope, and every true edge is a union of
    listed edges, which is all :meth:`clip` and :meth:`slab` need to find the vertices of a
    clipped polytope: the vertices on the kept side plus the crossings of edges with the plane
    (the extra crossings of non-edges lie inside the polytope, so they change nothing).
    """

    def __init__(self, vertices: np.ndarray, edges: np.ndarray | None):
        self.vertices = vertices
        self.edges = edges

    @classmethod
    def hull(cls, points: np.ndarray) -> _Polytope:
        """The convex hull of ``points``; flat, collinear and single-point sets included."""
        from scipy.spatial import ConvexHull, QhullError  # on a fit only (0.7 s to import)

        points = np.asarray(points, dtype=float)
        try:
            hull = ConvexHull(points)
        except (QhullError, ValueError):
            return cls._degenerate_hull(points)
        idx = hull.vertices
        remap = np.full(len(points), -1)
        remap[idx] = np.arange(len(idx))
        s = np.sort(remap[hull.simplices], axis=1)
        n = len(idx)
        keys = np.unique(np.concatenate([s[:, 0] * n + s[:, 1], s[:, 1] * n + s[:, 2],
                                         s[:, 0] * n + s[:, 2]]))
        return cls(points[idx], np.column_stack([keys // n, keys % n]))

    @classmethod
    def _degenerate_hull(cls, points: np.ndarray) -> _Polytope:
        from scipy.spatial import ConvexHull, QhullError

        centre = points.mean(axis=0)
        _, sv, vt = np.linalg.svd(points - centre)
        rank = int(np.sum(sv > 1e-9 * max(float(sv[0]), 1e-300))) if len(sv) else 0
        if rank == 2:
            try:
                poly = ConvexHull((points - centre) @ vt[:2].T)
            except (QhullError, ValueError):
                rank = 1
            else:
                ring = poly.vertices  # counter-clockwise: consecutive vertices are edges
                n = len(ring)
                edges = np.column_stack([np.arange(n), (np.arange(n) + 1) % n])
                return cls(points[ring], edges)
        if rank >= 1:
            t = (points - centre) @ vt[0]
            return cls(points[[int(t.argmin()), int(t.argmax())]], np.array([[0, 1]]))
        return cls(points[:1], np.zeros((0, 2), dtype=int))

    def clip(self, a: np.ndarray, b: float, need_edges: bool = True) -> _Polytope | None:
        """The part with ``a . x <= b`` (None if empty); without edges if not ``need_edges``."""
        s = self.vertices @ a - b
        keep = s <= 0.0
        if not keep.any():
            return None
        if keep.all():
            return self
        p, q = self.edges[:, 0], self.edges[:, 1]
        cross = (s[p] < 0.0) != (s[q] < 0.0)
        cross &= (s[p] != 0.0) & (s[q] != 0.0)
        p, q = p[cross], q[cross]
        w = (s[p] / (s[p] - s[q]))[:, None]
        new = self.vertices[p] * (1.0 - w) + self.vertices[q] * w
        points = np.vstack([self.vertices[keep], new])
        return _Polytope.hull(points) if need_edges else _Polytope(points, None)


    def slab(self, u: np.ndarray, lo: float | None, hi: float | None) -> np.ndarray:
        """Vertices of the part with ``lo <= u . x <= hi`` (None: no bound; may be empty).

        Both planes cut the original edges (they are parallel), so no intermediate hull.
        """
        t = self.vertices @ u
        inside = np.ones(len(t), dtype=bool)
        if lo is not None:
            inside &= t >= lo
        if hi is not None:
            inside &= t <= hi
        parts = [self.vertices[inside]]
        p, q = self.edges[:, 0], self.edges[:, 1]
        for level in (lo, hi):
            if level is None:
                continue
            d = t - level
            cross = ((d[p] < 0.0) != (d[q] < 0.0)) & (d[p] != 0.0) & (d[q] != 0.0)
            a, b = p[cross], q[cross]
            w = (d[a] / (d[a] - d[b]))[:, None]
            parts.append(self.vertices[a] * (1.0 - w) + self.vertices[b] * w)
        return np.vstack(parts)


def _hull_volume(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return 0.0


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

        from scipy.optimize import minimize  # on a fit only (0.4 s to import)

        res = minimize(lambda x: x[3], np.array([0.0, 0.0, 0.0, 1.0]),
                       jac=lambda x: np.array([0.0, 0.0, 0.0, 1.0]),
                       constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                       method="SLSQP", options={"ftol": 1e-10, "maxiter": 100})
        c = c0 + scale * res.x[:3]
        r = float(np.sqrt(((points - c) ** 2).sum(axis=1).max()))
        if np.all(np.isfinite(c)) and r < r0:
            return c, r
    return c0, r0


def _slab_ball(hull: _Polytope, u: np.ndarray, lo: float | None, hi: float | None
               ) -> tuple[np.ndarray, float]:
    """Minimal ball of the hull's part with ``lo <= u . x <= hi`` (None: no bound)."""
    points = hull.slab(u, lo, hi)
    if len(points) == 0:
        return np.zeros(3), math.inf
    return _min_ball(points)


def _slabs(hull: _Polytope, u: np.ndarray, k: int, margin: float
           ) -> tuple[float, list[float | None]]:
    """Best ``k`` consecutive slabs along ``u`` with cuts on a grid: (cost, boundaries).

    A dynamic programme over ``_GRID`` evenly spaced interior cut levels; the cost is
    ``sum (r + margin)^3``, the boundaries are the k + 1 levels, None for the two extremes.
    """
    t = hull.vertices @ u
    tmin, tmax = float(t.min()), float(t.max())
    span = tmax - tmin
    if span <= 1e-9 * max(float(np.ptp(hull.vertices, axis=0).max()), 1e-300):
        return math.inf, []  # flat across u: no slabs
    grid = np.linspace(tmin, tmax, max(_GRID, k - 1) + 2)
    n = len(grid)

    def level(i: int) -> float | None:  # the extreme levels are not clipped at all
        return None if i in (0, n - 1) else float(grid[i])

    cost = {(i, j): (_slab_ball(hull, u, level(i), level(j))[1] + margin) ** 3
            for i in range(n - 1) for j in range(i + 1, n)}
    best = np.full((n, k + 1), np.inf)
    arg = np.zeros((n, k + 1), dtype=int)
    best[0, 0] = 0.0
    for m in range(1, k + 1):
        for j in range(1, n):
            for i in range(j):
                v = best[i, m - 1] + cost[i, j]
                if v < best[j, m]:
                    best[j, m], arg[j, m] = v, i
    idx, j = [n - 1], n - 1
    for m in range(k, 0, -1):
        j = int(arg[j, m])
        idx.append(j)
    return float(best[n - 1, k]), [level(i) for i in reversed(idx)]


def _refine_slabs(hull: _Polytope, u: np.ndarray, levels: list[float | None], margin: float
                  ) -> tuple[float, np.ndarray, np.ndarray]:
    """Golden-section coordinate descent on each interior cut level, between its neighbours.

    ``levels`` are the k + 1 slab boundaries (None for the two extremes); returns
    (sum (r + margin)^3, centres, radii) of the refined slabs.
    """
    k = len(levels) - 1
    levels = list(levels)
    t = hull.vertices @ u
    tmin, tmax = float(t.min()), float(t.max())
    balls = [_slab_ball(hull, u, levels[i], levels[i + 1]) for i in range(k)]

    def pair_cost(q: int, x: float) -> tuple[float, tuple[np.ndarray, float],
                                             tuple[np.ndarray, float]]:
        left = _slab_ball(hull, u, levels[q - 1], x)
        right = _slab_ball(hull, u, x, levels[q + 1])
        return (left[1] + margin) ** 3 + (right[1] + margin) ** 3, left, right

    golden = (math.sqrt(5.0) - 1.0) / 2.0
    for _sweep in range(_SWEEPS):
        for q in range(1, k):
            lo = tmin if levels[q - 1] is None else levels[q - 1]
            hi = tmax if levels[q + 1] is None else levels[q + 1]
            a, b = lo + 1e-3 * (hi - lo), hi - 1e-3 * (hi - lo)
            x1, x2 = b - golden * (b - a), a + golden * (b - a)
            f1, f2 = pair_cost(q, x1)[0], pair_cost(q, x2)[0]
            for _ in range(_GOLDEN_STEPS):
                if f1 <= f2:
                    b, x2, f2 = x2, x1, f1
                    x1 = b - golden * (b - a)
                    f1 = pair_cost(q, x1)[0]
                else:
                    a, x1, f1 = x1, x2, f2
                    x2 = a + golden * (b - a)
                    f2 = pair_cost(q, x2)[0]
            x = x1 if f1 <= f2 else x2
            trial, left, right = pair_cost(q, x)
            current = (balls[q - 1][1] + margin) ** 3 + (balls[q][1] + margin) ** 3
            if trial < current:
                levels[q], balls[q - 1], balls[q] = x, left, right
    total = float(sum((r + margin) ** 3 for _, r in balls))
    return total, np.array([c for c, _ in balls]), np.array([r for _, r in balls])


def _power_cells(hull: _Polytope, centres: np.ndarray, radii: np.ndarray
                 ) -> list[np.ndarray | None]:
    """Vertices of the hull's power-diagram cells of the given balls (None when empty)."""
    k = len(centres)
    cells: list[np.ndarray | None] = []
    sq = (centres**2).sum(axis=1) - radii**2
    for i in range(k):
        cell: _Polytope | None = hull
        others = [j for j in range(k) if j != i]
        for n, j in enumerate(others):
            # |x - c_i|^2 - r_i^2 <= |x - c_j|^2 - r_j^2  <=>  2 (c_j - c_i) . x <= sq_j - sq_i
            cell = cell.clip(2.0 * (centres[j] - centres[i]), sq[j] - sq[i],
                             need_edges=n < len(others) - 1)
            if cell is None:
                break
        cells.append(None if cell is None else cell.vertices)
    return cells


def _fit_points(points: np.ndarray, k: int, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """``k`` balls whose union contains the convex hull of ``points``: (centres, radii)."""
    hull = _Polytope.hull(np.asarray(points, dtype=float))
    verts = hull.vertices
    if k == 1 or len(verts) < 2:
        c, r = _min_ball(verts)
        centres, radii = np.tile(c, (k, 1)), np.full(k, r + margin)
    else:
        centred = verts - verts.mean(axis=0)
        _, axes = np.linalg.eigh(centred.T @ centred)
        axes = axes.T[::-1]  # principal axis first
        extent = np.ptp(verts @ axes.T, axis=0)
        fits = [(_slabs(hull, u, k, margin), u) for u, e in zip(axes, extent, strict=True)
                if e >= _AXIS_EXTENT_RATIO * extent[0]]
        (_, levels), u = min(fits, key=lambda fit: fit[0][0])
        cost, c, r = _refine_slabs(hull, u, levels, margin)
        # Power-diagram Lloyd iterations: every step is a valid cover (the cells of the current
        # balls tile the hull and each new ball is the minimal ball of its cell).
        best = (cost, c, r)
        prev = math.inf
        for _ in range(_LLOYD_ITERATIONS):
            cells = _power_cells(hull, c, r + margin)
            if any(cell is None for cell in cells):
                break  # a ball lost its cell: keep k balls, stop here
            balls = [_min_ball(cell) for cell in cells if cell is not None]
            c = np.array([b[0] for b in balls])
            r = np.array([b[1] for b in balls])
            cost = float(((r + margin) ** 3).sum())
            if cost < best[0]:
                best = (cost, c, r)
            if abs(prev - cost) <= 1e-5 * cost:
                break
            prev = cost
        centres, radii = best[1], best[2] + margin
    # Safety net against rounding: every original point inside the union, with the margin.
    gap = (np.linalg.norm(points[:, None, :] - centres[None], axis=2) - radii).min(axis=1).max()
    if gap > -margin:
        radii = radii + (gap + margin)
    return centres, radii


#: Bump when the fitting or its file layout changes: it names the on-disk cache entries.
FIT_VERSION = 2


def _cache_file(model: str, finger_opening: float, per_link: int, margin: float,
                links: tuple[str, ...] | None) -> pathlib.Path | None:
    """Where a fit is kept between runs (``$LGPFORCE_CACHE`` or ``~/.cache/lgpforce``),
    named by the URDF (path, size, mtime) and the fit's arguments; None to not cache."""
    try:
        urdf = robot_urdf(model)
        st = urdf.stat()
    except (OSError, ValueError):
        return None
    text = repr((FIT_VERSION, str(urdf.resolve()), st.st_size, st.st_mtime_ns,
                 float(finger_opening), per_link, float(margin), links))
    return cache_file("spheres", text, ".bin")


def _encode(fits: tuple[LinkSpheres, ...]) -> bytes:
    """A fit as its file holds it: a JSON line of the links and their sphere counts, then
    every link's centres (n x 3) and radii (n) as little-endian float64. (An ``.npz`` took
    about 0.4 ms an array to read, 8 ms for the ten links of a fresh process's first fit.)"""
    header = {"names": [f.frame for f in fits], "counts": [len(f.radii) for f in fits]}
    body = [np.ascontiguousarray(a, "<f8").tobytes() for f in fits for a in (f.centres, f.radii)]
    return json.dumps(header).encode() + b"\n" + b"".join(body)


def _decode(data: bytes) -> tuple[LinkSpheres, ...]:
    """The fit :func:`_encode` wrote (ValueError for a file that is not one)."""
    line, _, body = data.partition(b"\n")
    header = json.loads(line)
    values = np.frombuffer(body, "<f8")
    if values.size != 4 * sum(header["counts"]) or len(header["names"]) != len(header["counts"]):
        raise ValueError("a sphere fit of another size")
    out, at = [], 0
    for name, n in zip(header["names"], header["counts"], strict=True):
        centres = values[at:at + 3 * n].reshape(n, 3)
        radii = values[at + 3 * n:at + 4 * n]
        out.append(LinkSpheres(str(name), _readonly(centres), _readonly(radii)))
        at += 4 * n
    return tuple(out)


@functools.lru_cache(maxsize=32)
def _fit_cached(model: str, finger_opening: float, per_link: int, margin: float,
                links: tuple[str, ...] | None) -> tuple[LinkSpheres, ...]:
    path = _cache_file(model, finger_opening, per_link, margin, links)
    if path is not None and path.exists():
        try:
            return _decode(path.read_bytes())
        except (OSError, KeyError, TypeError, ValueError):
            pass  # unreadable: fit again and overwrite
    out = _fit(model, finger_opening, per_link, margin, links)
    if path is not None:  # a read-only home: fit every run
        write_atomically(path, _encode(out))
    return out


def _fit(model: str, finger_opening: float, per_link: int, margin: float,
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
    ``margin`` [m] (>= 0) is added to every radius. ``links`` are frame names (or one name);
    by default every moving link that has collision geometry, in the collision model's order
    (for the Panda ``panda_link1`` ... ``panda_link7``, ``panda_hand``, ``panda_leftfinger``,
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
    return _hull_volume(np.asarray(points[link]))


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
