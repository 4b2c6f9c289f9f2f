"""Tests of the meshcat viewer: scene contents, the animation, static HTML and a real render.

Most tests record the meshcat commands with an in-process window (no server); the HTML
tests start a private meshcat server on 127.0.0.1, and the render test runs headless
Chromium (Debian package ``chromium``) when it is installed.
"""

from __future__ import annotations

import base64
import copy
import pathlib
import re
import urllib.request
from typing import Any

import meshcat
import numpy as np
import pinocchio as pin
import pytest
import umsgpack

from lgpforce import load_problem, solve_skeleton, viewer
from lgpforce.collision import vise_boxes
from lgpforce.spatial import list_to_pose

ROOT = pathlib.Path(__file__).resolve().parents[1]
CHROMIUM = pathlib.Path("/usr/bin/chromium")
BOTTLE_SKELETON = "contact_twist left palm cap bottle; remove_cap left cap bottle top"
CUTTING_SKELETON = "close_vise vise cucumber; pick left knife top; slice_cut left knife cucumber"


class RecordingWindow:
    """Stands in for meshcat's ZMQ window: keeps the lowered commands, sends nothing."""

    def __init__(self) -> None:
        self.commands: list[dict[str, Any]] = []

    def send(self, command: Any) -> None:
        self.commands.append(command.lower())

    def last(self, kind: str, path: str, prop: str | None = None) -> dict[str, Any]:
        for cmd in reversed(self.commands):
            if cmd["type"] == kind and cmd["path"] == path and (
                    prop is None or cmd.get("property") == prop):
                return cmd
        raise KeyError(f"no {kind} command for {path} {prop or ''}")


def recording_visualizer() -> tuple[meshcat.Visualizer, RecordingWindow]:
    window = RecordingWindow()
    return meshcat.Visualizer(window=window), window


def matrix(cmd: dict[str, Any]) -> np.ndarray:
    """A set_transform command's matrix (meshcat sends it column-major)."""
    return np.asarray(cmd["matrix"], float).reshape(4, 4).T


@pytest.fixture(scope="module")
def bottle() -> tuple[dict, Any]:
    problem = load_problem(ROOT / "problems/bottle_pushtwist_mat.yaml")
    result = solve_skeleton(problem, BOTTLE_SKELETON)
    assert result.plan["status"] == "solved", result.plan["violations"]
    return result.plan, problem


@pytest.fixture(scope="module")
def cutting() -> tuple[dict, Any]:
    problem = load_problem(ROOT / "problems/cutting_knife_top_soft.yaml")
    result = solve_skeleton(problem, CUTTING_SKELETON)
    assert result.plan["status"] == "solved", result.plan["violations"]
    return result.plan, problem


# --- the scene --------------------------------------------------------------------------------


def test_scene_places_robot_base_objects_and_surfaces(bottle):
    plan, problem = bottle
    plan = copy.deepcopy(plan)
    base = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, 0.7), np.array([0.1, -0.2, 0.03]))
    plan["robots"][0]["base"] = [*base.translation, *pin.Quaternion(base.rotation).coeffs()]
    vis, window = recording_visualizer()
    scene = viewer.build_scene(plan, problem, vis, keyframe=1)

    # The robot's root node carries its base; the links below it are plain model FK.
    root = matrix(window.last("set_transform", "/meshcat/robots/left"))
    np.testing.assert_allclose(root, base.homogeneous, atol=1e-9)
    q = np.array(plan["keyframes"][1]["q"]["left"])
    model = scene.robots["left"].model
    data = model.createData()
    pin.forwardKinematics(model, data, q)
    hand_joint = model.getJointId("panda_joint7")
    link7 = matrix(window.last("set_transform", "/meshcat/robots/left/visuals/panda_link7_0"))
    np.testing.assert_allclose(link7[:3, 3], data.oMi[hand_joint].translation, atol=1e-6)
    np.testing.assert_allclose(scene.robots["left"].frame(q),
                               base.homogeneous @ viewer_tcp(model, q), atol=1e-9)

    # Objects: the node is the object frame; the shape is centred half its height above.
    for name in ("bottle", "cap", "pusher"):
        node = matrix(window.last("set_transform", f"/meshcat/objects/{name}"))
        np.testing.assert_allclose(node, list_to_pose(plan["keyframes"][1]["objects"][name]
                                                      ["pose"]), atol=1e-9)
        shape = window.last("set_object", f"/meshcat/objects/{name}/shape")
        geometry = shape["object"]["geometries"][0]
        assert geometry["type"] == "CylinderGeometry"
        offset = matrix(window.last("set_transform", f"/meshcat/objects/{name}/shape"))
        height = problem.object(name).shape.height
        np.testing.assert_allclose(offset[:3, 3], [0.0, 0.0, height / 2], atol=1e-12)
        np.testing.assert_allclose(offset[:3, 1], [0.0, 0.0, 1.0], atol=1e-12)  # y axis up
        assert geometry["height"] == pytest.approx(height)

    # Surfaces: top face at centre.z, distinct colours for the table and the red mat.
    colours = {}
    for surface in problem.surfaces:
        path = f"/meshcat/surfaces/{surface.name}"
        T = matrix(window.last("set_transform", path))
        box = window.last("set_object", path)["object"]
        size = box["geometries"][0]
        assert T[2, 3] + size["depth"] / 2 == pytest.approx(surface.centre[2])
        assert (size["width"], size["height"]) == pytest.approx(tuple(surface.size))
        colours[surface.name] = box["materials"][0]["color"]
    assert colours["red_mat"] != colours["table"]
    red = colours["red_mat"]
    assert (red >> 16) > 2 * ((red >> 8) & 0xFF) and (red >> 16) > 2 * (red & 0xFF)


def viewer_tcp(model: pin.Model, q: np.ndarray) -> np.ndarray:
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[model.getFrameId("panda_hand_tcp")].homogeneous


def test_grasp_frame_matches_the_certificate(cutting):
    """FK(q, grasp frame) @ relative_pose reproduces every held object's pose."""
    plan, problem = cutting
    vis, _ = recording_visualizer()
    scene = viewer.build_scene(plan, problem, vis)
    held = 0
    for kf in plan["keyframes"]:
        for entry in kf["objects"].values():
            att = entry["attached"]
            if att["kind"] == "held":
                T = scene.robots[att["robot"]].frame(kf["q"][att["robot"]])
                T = T @ list_to_pose(att["relative_pose"])
                np.testing.assert_allclose(T, list_to_pose(entry["pose"]), atol=1e-3)
                held += 1
    assert held == 2


def test_vise_jaws_open_and_close(cutting):
    plan, problem = cutting
    vis, window = recording_visualizer()
    scene = viewer.build_scene(plan, problem, vis, keyframe=0)
    vise = problem.vises[0]
    jaw = matrix(window.last("set_transform", "/meshcat/vises/vise/jaw+y"))
    expected = dict((p, T) for p, _s, T in vise_boxes(problem, vise, vise.max_opening))
    np.testing.assert_allclose(jaw, expected["jaw+y"], atol=1e-12)
    viewer.set_keyframe(scene, 1)  # closed on the 4 cm cucumber
    jaw = matrix(window.last("set_transform", "/meshcat/vises/vise/jaw+y"))
    expected = dict((p, T) for p, _s, T in vise_boxes(problem, vise, 0.04))
    np.testing.assert_allclose(jaw, expected["jaw+y"], atol=1e-12)
    assert window.last("set_object", "/meshcat/vises/vise/pedestal")


def test_operation_overlays(bottle):
    plan, problem = bottle
    vis, window = recording_visualizer()
    viewer.build_scene(plan, problem, vis, keyframe=1)
    (op,) = plan["forceful_operations"]
    origin = list_to_pose(op["task_frame"])[:3, 3]
    force = np.array(op["exerted_wrench_world"][:3])
    arrow = matrix(window.last("set_transform", "/meshcat/operations/op0/force"))
    np.testing.assert_allclose(arrow[:3, 3], origin, atol=1e-12)  # the tip at the task frame
    np.testing.assert_allclose(arrow[:3, 1], force / np.linalg.norm(force), atol=1e-9)
    arc = matrix(window.last("set_transform", "/meshcat/operations/op0/torque"))
    np.testing.assert_allclose(arc[:3, 2], [0.0, 0.0, 1.0], atol=1e-9)  # 0.4 N*m about +z
    triads = {c["path"] for c in window.commands if c["type"] == "set_transform"
              and c["path"].startswith("/meshcat/operations/op0/frames/")
              and c["path"].count("/") == 5}
    frames = {tuple(np.round(c["frame"], 6)) for c in op["chain"]}
    assert len(triads) == len(frames) >= 2
    assert window.last("set_property", "/meshcat/operations/op0", "visible")["value"] is True
    assert window.last("set_property", "/meshcat/labels/k1", "visible")["value"] is True
    assert window.last("set_property", "/meshcat/labels/k2", "visible")["value"] is False


# --- the animation ----------------------------------------------------------------------------


def test_animation_follows_keyframes_and_the_hand(cutting):
    plan, problem = cutting
    plan = copy.deepcopy(plan)
    plan["trajectory"] = {}  # a plan without the path level: keyframe interpolation
    vis, _ = recording_visualizer()
    scene = viewer.build_scene(plan, problem, vis)
    fps, seconds = 10, 1.0
    anim = viewer.animate(plan, problem, vis, fps=fps, seconds_per_action=seconds, scene=scene)
    per_action = round(fps * seconds)
    n = len(plan["keyframes"])
    clips = {path.lower(): clip for path, clip in anim.clips.items()}

    # The knife: at each keyframe where the plan puts it, held in between.
    knife = clips["/meshcat/objects/knife"]
    positions = knife.tracks["position"]
    for k in range(n):
        frame = k * per_action
        at = positions.values[positions.frames.index(frame)]
        np.testing.assert_allclose(at, plan["keyframes"][k]["objects"]["knife"]["pose"][:3],
                                   atol=1e-6)
    motion = max(1, round(viewer.MOTION_FRACTION * per_action))
    mid = 2 * per_action + motion // 2  # halfway through slice_cut, held all along
    s = (mid - 2 * per_action) / motion
    q0 = np.array(plan["keyframes"][2]["q"]["left"])
    q1 = np.array(plan["keyframes"][3]["q"]["left"])
    rel = list_to_pose(plan["keyframes"][3]["objects"]["knife"]["attached"]["relative_pose"])
    expected = scene.robots["left"].frame((1 - s) * q0 + s * q1) @ rel
    np.testing.assert_allclose(positions.values[positions.frames.index(mid)], expected[:3, 3],
                               atol=1e-6)
    straight = (1 - s) * np.array(plan["keyframes"][2]["objects"]["knife"]["pose"][:3]) \
        + s * np.array(plan["keyframes"][3]["objects"]["knife"]["pose"][:3])
    assert np.linalg.norm(expected[:3, 3] - straight) > 1e-3  # the hand does not go straight

    # The robot links are animated every frame; the vise closes during action 1.
    link = clips["/meshcat/robots/left/visuals/panda_hand_0"]
    assert link.tracks["position"].frames == list(range((n - 1) * per_action + 1))
    jaw = clips["/meshcat/vises/vise/jaw+y"].tracks["position"]
    gap0 = jaw.values[jaw.frames.index(0)][1] - problem.vises[0].centre[1]
    gap1 = jaw.values[jaw.frames.index(per_action)][1] - problem.vises[0].centre[1]
    assert gap0 == pytest.approx(0.05 + 0.01) and gap1 == pytest.approx(0.02 + 0.01)

    # Visibility: one label at a time; the operations only around keyframe 3.
    for k in range(1, n):
        track = clips[f"/meshcat/labels/k{k}"].tracks["visible"]
        shown = dict(zip(track.frames, track.values, strict=True))
        assert shown[(k - 1) * per_action] is True
        assert shown[k * per_action] is (k == n - 1)
    for i, op in enumerate(plan["forceful_operations"]):
        assert op["keyframe"] == 3
        track = clips[f"/meshcat/operations/op{i}"].tracks["visible"]
        on = [f for f, v in zip(track.frames, track.values, strict=True) if v]
        assert on and 2 * per_action < on[0] < 3 * per_action


# --- HTML ---------------------------------------------------------------------------------------


def decode_commands(html: str) -> list[dict[str, Any]]:
    blobs = re.findall(r"data:application/octet-binary;base64,([A-Za-z0-9+/=]+)", html)
    return [umsgpack.unpackb(base64.b64decode(b)) for b in blobs]


@pytest.fixture(scope="module")
def bottle_html(bottle, tmp_path_factory) -> pathlib.Path:
    plan, problem = bottle
    path = tmp_path_factory.mktemp("viewer") / "bottle.html"
    assert viewer.write_html(plan, problem, path) == path
    return path


def test_write_html_is_self_contained(bottle, bottle_html):
    html = bottle_html.read_text(encoding="utf-8")
    assert bottle_html.stat().st_size > 100_000
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", html, re.IGNORECASE)
    assert 'src="http' not in html and 'href="http' not in html
    assert "<script src" not in html and "MeshCat.Viewer" in html
    commands = decode_commands(html)
    kinds = {c["type"] for c in commands}
    assert {"set_object", "set_transform", "set_property", "set_animation"} <= kinds
    objects = {c["path"] for c in commands if c["type"] == "set_object"}
    assert {"/meshcat/objects/bottle/shape", "/meshcat/objects/cap/shape",
            "/meshcat/surfaces/table", "/meshcat/surfaces/red_mat",
            "/meshcat/robots/left/visuals/panda_hand_0", "/meshcat/labels/k1"} <= objects
    (animation,) = [c for c in commands if c["type"] == "set_animation"]
    animated = {a["path"] for a in animation["animations"]}
    assert "/meshcat/robots/left/visuals/panda_link4_0" in animated
    assert "/meshcat/operations/op0" in animated


def test_show_serves_on_loopback(bottle):
    plan, problem = bottle
    url = viewer.show(plan, problem)
    try:
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as response:  # noqa: S310 - loopback
            assert response.status == 200
            assert b"meshcat" in response.read().lower()
    finally:
        viewer.stop_live_viewers()


# --- a real render ------------------------------------------------------------------------------


def colour_counts(png: pathlib.Path) -> dict[str, int]:
    from PIL import Image  # a meshcat dependency

    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert image.shape == (768, 1024, 3)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return {
        "distinct": len(np.unique(image.reshape(-1, 3) // 4, axis=0)),
        "std": int(image.std()),
        "red mat": int(((r > 140) & (g < 90) & (b < 90)).sum()),
        "robot white": int(((r > 215) & (g > 215) & (b > 215) & (np.abs(r - b) < 12))
                           [100:700].sum()),
        "force orange": int(((r > 200) & (g > 60) & (g < 150) & (b < 60)).sum()),
        "torque magenta": int(((r > 150) & (g < 80) & (b > 60) & (b < 160)).sum()),
    }


@pytest.mark.skipif(not CHROMIUM.exists(),
                    reason="headless render needs /usr/bin/chromium "
                           "(Debian: apt-get install -y chromium)")
def test_html_renders_in_headless_chromium(bottle_html, tmp_path):
    counts = {}
    for k in (0, 1):  # before the push-twist, and during it
        png = tmp_path / f"bottle_{k}.png"
        log = viewer.screenshot(bottle_html, png, chromium=str(CHROMIUM), budget_ms=8000,
                                keyframe=k)
        assert "Uncaught" not in log, log[-3000:]
        assert "ColladaLoader" in log  # the page ran and parsed the robot meshes
        counts[k] = colour_counts(png)
    for k, c in counts.items():
        assert c["distinct"] > 300 and c["std"] > 20, f"keyframe {k}: a blank render? {c}"
        assert c["red mat"] > 2000, f"keyframe {k}: the red mat is not in the picture: {c}"
        assert c["robot white"] > 2000, f"keyframe {k}: no robot in the picture: {c}"
    # The force arrow and torque arc are drawn at the cap during the operation only.
    assert counts[1]["force orange"] > counts[0]["force orange"] + 100, counts
    assert counts[1]["torque magenta"] > counts[0]["torque magenta"] + 150, counts


def test_screenshot_needs_a_browser(tmp_path):
    with pytest.raises(FileNotFoundError, match="apt-get install -y chromium"):
        viewer.screenshot(tmp_path / "x.html", tmp_path / "x.png",
                          chromium=str(tmp_path / "no-such-chromium"))


def test_animation_follows_the_optimised_path(cutting):
    """With the path level's trajectory in the certificate, an action plays its transit and
    then its forceful motions: the arm ends where the slice ends, and the carried knife stays
    in the hand."""
    plan, problem = cutting
    traj = plan["trajectory"]
    assert traj.get("method") == "optimised"
    vis, _window = recording_visualizer()
    scene = viewer.build_scene(plan, problem, vis)
    k = plan["forceful_operations"][0]["keyframe"]
    segs = [g for g in traj["segments"] if g["to"] == k]
    assert segs[0]["kind"] == "transit" and {g["kind"] for g in segs[1:]} == {"operation"}
    start = viewer._path_state(scene, k, 0.0)
    end = viewer._path_state(scene, k, 1.0)
    path = traj["robots"]["left"]
    assert np.allclose(start.q["left"], path[segs[0]["samples"][0]])
    assert np.allclose(end.q["left"], path[segs[-1]["samples"][-1]])
    rel = list_to_pose(segs[-1]["objects"]["knife"]["relative_pose"])
    assert np.allclose(end.poses["knife"], scene.robots["left"].frame(end.q["left"]) @ rel)
    # from the keyframe (end of the transit) the press and the slice move the blade on
    lengths = [len(g["samples"]) - 1 for g in segs]
    at_keyframe = viewer._path_state(scene, k, lengths[0] / sum(lengths))
    moved = np.linalg.norm(end.poses["knife"][:3, 3] - at_keyframe.poses["knife"][:3, 3])
    assert 0.02 < moved < 0.05
