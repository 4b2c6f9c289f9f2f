"""Sphere covers of the Panda links: containment of the collision meshes, FK distance bounds."""

from __future__ import annotations

import itertools

import coal
import numpy as np
import pinocchio as pin
import pytest

from lgpforce.robots import load_arm_with_geometry
from lgpforce.spheres import (
    LinkSpheres,
    fit_link_spheres,
    link_hull_volume,
    link_points,
    sphere_placements,
)

MOVING_LINKS = [f"panda_link{i}" for i in range(1, 8)] + [
    "panda_hand",
    "panda_leftfinger",
    "panda_rightfinger",
]
SURFACE_SAMPLES = 2000
MARGIN = 0.005
TOL = 1e-9


@pytest.fixture(scope="module")
def spheres() -> dict[str, LinkSpheres]:
    return {ls.frame: ls for ls in fit_link_spheres()}


@pytest.fixture(scope="module")
def arm() -> tuple[pin.Model, pin.GeometryModel]:
    model, collision, _visual = load_arm_with_geometry()
    return model, collision


def random_configurations(model: pin.Model, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(model.lowerPositionLimit, model.upperPositionLimit, size=(n, model.nq))


def surface_samples(shape: coal.CollisionGeometry, n: int, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, n area-uniform random points on the surface) in the shape's own frame."""
    if isinstance(shape, coal.BVHModelBase):
        verts = np.asarray(shape.vertices(), dtype=float)
        tris = np.array([[shape.tri_indices(i)[j] for j in range(3)]
                         for i in range(shape.num_tris)])
    elif isinstance(shape, coal.Box):
        h = np.asarray(shape.halfSide, dtype=float)
        verts = np.array(list(itertools.product((-1.0, 1.0), repeat=3))) * h
        # 12 triangles: two per face (corner index bits are x, y, z from most significant).
        quads = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4),
                 (1, 3, 7, 5)]
        tris = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    else:
        raise AssertionError(f"unexpected collision shape {type(shape).__name__}")
    p0, p1, p2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    area = np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1) / 2
    pick = rng.choice(len(tris), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    pts = p0[pick] + u[:, None] * (p1[pick] - p0[pick]) + v[:, None] * (p2[pick] - p0[pick])
    return verts, pts


def slack(points: np.ndarray, ls: LinkSpheres) -> np.ndarray:
    """For each point: how deep it lies inside the union of the spheres (negative: outside)."""
    d = np.linalg.norm(points[:, None, :] - ls.centres[None], axis=2) - ls.radii
    return -d.min(axis=1)


def test_api_counts_and_immutability(spheres: dict[str, LinkSpheres]) -> None:
    first = fit_link_spheres()
    assert [ls.frame for ls in first] == MOVING_LINKS  # link0 is static: not by default
    for ls in first:
        assert ls.centres.shape == (3, 3) and ls.radii.shape == (3,)
        assert len(ls) == 3
        assert np.all(ls.radii > 0) and np.all(np.isfinite(ls.centres))
        assert not ls.centres.flags.writeable and not ls.radii.flags.writeable
        with pytest.raises(ValueError):
            ls.radii[0] = 1.0
    again = fit_link_spheres()
    assert again is not first and again[0] is first[0]  # cached, fresh list
    again.clear()
    assert len(fit_link_spheres()) == len(MOVING_LINKS)


def test_links_argument_and_other_counts() -> None:
    for k in (1, 2, 5):
        fits = fit_link_spheres(per_link=k, margin=0.0, links=["panda_link4", "panda_hand"])
        assert [ls.frame for ls in fits] == ["panda_link4", "panda_hand"]
        points = link_points()
        for ls in fits:
            assert len(ls) == k and np.all(ls.radii > 0)
            assert slack(np.asarray(points[ls.frame]), ls).min() >= -TOL
    (base,) = fit_link_spheres(links=["panda_link0"])
    assert base.frame == "panda_link0" and len(base) == 3


@pytest.mark.parametrize("kwargs", [{"per_link": 0}, {"per_link": 2.5}, {"margin": -0.01},
                                    {"margin": float("nan")}, {"links": ["panda_link9"]}])
def test_invalid_arguments(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        fit_link_spheres(**kwargs)


def test_meshes_inside_spheres(spheres: dict[str, LinkSpheres],
                               arm: tuple[pin.Model, pin.GeometryModel]) -> None:
    """Every vertex and 2,000 surface samples per geometry, in the link frame, with the margin.

    The link-frame points are computed independently of the fitter: forward kinematics at a
    random configuration, then ``oMf[link]^-1 * oMg[geometry]``.
    """
    model, collision = arm
    data, gdata = model.createData(), pin.GeometryData(collision)
    q = random_configurations(model, 1, seed=3)[0]
    pin.framesForwardKinematics(model, data, q)
    pin.updateGeometryPlacements(model, data, collision, gdata, q)
    rng = np.random.default_rng(7)
    seen = set()
    for gid, go in enumerate(collision.geometryObjects):
        link = model.frames[go.parentFrame].name
        if link not in spheres:
            continue
        seen.add(link)
        link_M_geom = data.oMf[go.parentFrame].actInv(gdata.oMg[gid])
        verts, samples = surface_samples(go.geometry, SURFACE_SAMPLES, rng)
        for what, pts in (("vertex", verts), ("surface sample", samples)):
            local = pts @ link_M_geom.rotation.T + link_M_geom.translation
            s = slack(local, spheres[link])
            worst = int(s.argmin())
            # The construction covers the hull with the full margin to spare.
            assert s[worst] >= MARGIN - TOL, (
                f"{go.name}: {what} {local[worst]} is {MARGIN - s[worst]:.2e} m short of the "
                f"margin inside the spheres of {link}")
    assert seen == set(MOVING_LINKS)


def link_geometries(model: pin.Model, collision: pin.GeometryModel
                    ) -> dict[str, list[tuple[int, coal.CollisionGeometry]]]:
    """Per link: (geometry id, convex coal shape) for signed distances (GJK/EPA)."""
    out: dict[str, list[tuple[int, coal.CollisionGeometry]]] = {}
    for gid, go in enumerate(collision.geometryObjects):
        shape = go.geometry
        if isinstance(shape, coal.BVHModelBase):
            shape.buildConvexRepresentation(False)
            shape = shape.convex
        out.setdefault(model.frames[go.parentFrame].name, []).append((gid, shape))
    return out


def coal_distance(geoms_a, geoms_b, gdata: pin.GeometryData) -> float:
    req = coal.DistanceRequest()
    best = np.inf
    for (ga, sa), (gb, sb) in itertools.product(geoms_a, geoms_b):
        res = coal.DistanceResult()
        Ta, Tb = gdata.oMg[ga], gdata.oMg[gb]
        coal.distance(sa, coal.Transform3s(Ta.rotation, Ta.translation),
                      sb, coal.Transform3s(Tb.rotation, Tb.translation), req, res)
        best = min(best, res.min_distance)
    return float(best)


def sphere_distance(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    (ca, ra), (cb, rb) = a, b
    d = np.linalg.norm(ca[:, None, :] - cb[None], axis=2) - ra[:, None] - rb[None]
    return float(d.min())


def test_sphere_distance_is_lower_bound(spheres: dict[str, LinkSpheres],
                                        arm: tuple[pin.Model, pin.GeometryModel]) -> None:
    """At 50 random configurations: sphere distance <= coal mesh distance, for link pairs.

    Pairs: every two default links on joints at least two apart (link1 vs hand, link2 vs the
    fingers, ...). When the meshes are separated (coal distance >= 0) the spheres contain them,
    so ``sphere_distance <= coal_distance``. When they penetrate (coal's signed distance < 0,
    minus the penetration depth) the spheres must report contact (``sphere_distance < 0``);
    the min over sphere pairs of ``|c_i - c_j| - r_i - r_j`` is not the penetration depth of
    the unions, so ``<= coal_distance`` is not implied there and only checked when separated.
    """
    model, collision = arm
    data, gdata = model.createData(), pin.GeometryData(collision)
    geoms = link_geometries(model, collision)
    joint_of = {n: model.frames[model.getFrameId(n)].parentJoint for n in MOVING_LINKS}
    pairs = [(a, b) for a, b in itertools.combinations(MOVING_LINKS, 2)
             if abs(joint_of[a] - joint_of[b]) >= 2]
    assert ("panda_link1", "panda_hand") in pairs
    separated = penetrating = 0
    for q in random_configurations(model, 50, seed=11):
        pin.framesForwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, collision, gdata, q)
        for a, b in pairs:
            d_mesh = coal_distance(geoms[a], geoms[b], gdata)
            d_sph = sphere_distance(sphere_placements(model, data, [spheres[a]]),
                                    sphere_placements(model, data, [spheres[b]]))
            if d_mesh >= 0.0:
                separated += 1
                assert d_sph <= d_mesh + 1e-6, f"{a} vs {b} at q={q}: {d_sph} > {d_mesh}"
                # ... and the bound is not vacuous: at most 10 cm loose (7.6 cm seen).
                assert d_sph >= d_mesh - 0.1
            else:
                penetrating += 1
                assert d_sph < 0.0, f"{a} vs {b} at q={q}: meshes collide, spheres {d_sph}"
    assert separated > 0 and penetrating > 0


def test_sphere_placements_match_frames(spheres: dict[str, LinkSpheres],
                                        arm: tuple[pin.Model, pin.GeometryModel]) -> None:
    model, _collision = arm
    data = model.createData()
    q = random_configurations(model, 1, seed=5)[0]
    pin.framesForwardKinematics(model, data, q)
    fits = list(spheres.values())
    centres, radii = sphere_placements(model, data, fits)
    assert centres.shape == (3 * len(fits), 3) and radii.shape == (3 * len(fits),)
    oMf = data.oMf[model.getFrameId("panda_hand")]
    i = 3 * MOVING_LINKS.index("panda_hand")
    np.testing.assert_allclose(centres[i], oMf.act(spheres["panda_hand"].centres[0]))
    empty_c, empty_r = sphere_placements(model, data, [])
    assert empty_c.shape == (0, 3) and empty_r.shape == (0,)


def test_volume_ratios_are_moderate(spheres: dict[str, LinkSpheres]) -> None:
    """sum(sphere volumes) / hull volume: >= 1 (a cover) and not wasteful for the arm links."""
    for name, ls in spheres.items():
        ratio = ls.volume() / link_hull_volume(link=name)
        assert ratio >= 1.0
        assert ratio <= (4.0 if "finger" not in name else 8.0), (name, ratio)


def test_fits_are_cached_on_disk_and_survive_a_corrupt_file(tmp_path, monkeypatch):
    import lgpforce.spheres as sp

    monkeypatch.setenv("LGPFORCE_CACHE", str(tmp_path))
    sp._fit_cached.cache_clear()
    fresh = sp.fit_link_spheres(links=["panda_link7", "panda_hand"])
    files = list(tmp_path.glob("spheres-*.bin"))
    assert len(files) == 1
    sp._fit_cached.cache_clear()
    again = sp.fit_link_spheres(links=["panda_link7", "panda_hand"])
    for a, b in zip(fresh, again, strict=True):
        assert a.frame == b.frame and np.array_equal(a.centres, b.centres)
        assert np.array_equal(a.radii, b.radii)
    for corrupt in (b"not a fit", files[0].read_bytes()[:-8]):  # garbage, a truncated file
        files[0].write_bytes(corrupt)
        sp._fit_cached.cache_clear()
        refit = sp.fit_link_spheres(links=["panda_link7", "panda_hand"])
        assert all(np.array_equal(a.radii, b.radii) for a, b in zip(fresh, refit, strict=True))
    sp._fit_cached.cache_clear()
