"""Meshcat viewer for plan certificates: the scene, an animation, static HTML, a live viewer.

The scene is rebuilt from the certificate (``docs/plan-format.md``) and its problem file:

* robots with their visual meshes (Pinocchio's :class:`MeshcatVisualizer`), each under
  ``/meshcat/robots/<name>``, whose node transform is the robot's ``base`` pose, so the link
  transforms below it are the model's own forward kinematics;
* objects as boxes and cylinders under ``/meshcat/objects/<name>`` (the node is the object
  frame, the centre of its bottom face; the centred meshcat shape is offset below it);
* surfaces as thin boxes (top face at ``centre.z``), vise jaws and pedestal from
  :func:`lgpforce.collision.vise_boxes`;
* per forceful operation, under ``/meshcat/operations/op<i>``: an arrow for the exerted force
  ending at the task frame origin, a circular arrow for the exerted torque about that origin,
  and a small RGB triad per joint frame of its kinematic chain. They are drawn on top of the
  scene (no depth test) and only shown around the operation's keyframe;
* the action name as a camera-facing text plate (a PNG texture rendered with Pillow, which
  meshcat itself depends on). ``meshcat`` 0.3 has no text primitive (no ``SceneText``).

:func:`animate` turns the keyframes into a :class:`meshcat.animation.Animation`,
:func:`write_html` into a self-contained HTML file (three.js inlined, no network; open it as
``plan.html#keyframe=K`` for one keyframe, still), :func:`show` serves it live on
``127.0.0.1`` and :func:`screenshot` renders a page with headless Chromium.

meshcat's orbit camera always looks at the world origin, so the default view is made by
shifting the root node (``/meshcat``) by minus the view target: node transforms below it are
world poses, only the whole picture is offset.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import pathlib
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import meshcat
import meshcat.animation as mca
import meshcat.geometry as mg
import meshcat.transformations as mtf
import numpy as np
import pinocchio as pin
from pinocchio.visualize import MeshcatVisualizer

from lgpforce.collision import jaw_width, vise_boxes
from lgpforce.problem import Box, Cylinder, Problem, Vise, load_problem, shape_height
from lgpforce.robots import load_arm_with_geometry
from lgpforce.spatial import homogeneous, list_to_pose, rot_x, rot_z

__all__ = [
    "OPERATION_COLOURS",
    "Scene",
    "animate",
    "build_scene",
    "set_keyframe",
    "screenshot",
    "show",
    "stop_live_viewers",
    "write_html",
]

# --- colours (0xRRGGBB) -----------------------------------------------------------------------

TABLE_COLOUR = 0x9E9E9E
MAT_COLOURS = {"red": 0xC62828, "blue": 0x1E5BC6, "green": 0x2E7D32, "black": 0x303030}
MAT_DEFAULT_COLOUR = 0x00796B
OBJECT_COLOURS: dict[str, int] = {
    "bottle": 0x81D4FA,
    "cap": 0xFFB300,
    "nut": 0xC9A227,
    "bolt": 0x546E7A,
    "beam": 0xB0BEC5,
    "weight": 0x37474F,
    "knife": 0xE0E0E0,
    "pusher": 0x8E24AA,
    "spanner": 0x78909C,
    "vegetable": 0x43A047,
    "block": 0x8D6E63,
}
OBJECT_DEFAULT_COLOUR = 0xFF7043
VISE_JAW_COLOUR = 0x263238
VISE_PEDESTAL_COLOUR = 0x607D8B
#: Force arrow and torque arc colours, cycled over the operations of one keyframe.
OPERATION_COLOURS = [(0xFF6D00, 0xD81B60), (0xFFD600, 0x8E24AA), (0x00E5FF, 0x2962FF)]
TRIAD_COLOURS = (0xE53935, 0x43A047, 0x1E88E5)
BACKGROUND = ([0.93, 0.95, 0.97], [0.62, 0.67, 0.75])  # top, bottom: RGB in [0, 1]

# --- sizes ------------------------------------------------------------------------------------

MIN_ARROW_LENGTH, MAX_ARROW_LENGTH = 0.1, 0.3  # m: bounds on a plan's longest force arrow
FORCE_SCALE = 0.01  # m/N
MIN_FORCE = 0.05  # N: smaller forces get no arrow
MIN_TORQUE = 1e-3  # N*m: smaller torques get no arc
TORQUE_ARC_RADIUS = 0.045  # m
TRIAD_LENGTH = 0.05  # m
LABEL_HEIGHT = 0.07  # m: height of the action-name plate
MOTION_FRACTION = 0.65  # of each action's time: the motion; the rest holds the keyframe
OVERLAY_FROM = 0.8  # operation overlays appear when the motion is this far along

_ROBOTS, _OBJECTS, _SURFACES, _VISES, _OPS, _LABELS = (
    "robots", "objects", "surfaces", "vises", "operations", "labels")


# --- the scene --------------------------------------------------------------------------------


@dataclass
class _RobotView:
    name: str
    viz: MeshcatVisualizer
    model: pin.Model
    data: pin.Data
    base: np.ndarray
    tcp: int

    def frame(self, q: np.ndarray, frame_id: int | None = None) -> np.ndarray:
        """World pose of a frame (default: the grasp frame) at configuration ``q``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        fid = self.tcp if frame_id is None else frame_id
        return self.base @ self.data.oMf[fid].homogeneous

    def place(self, target: Any, q: np.ndarray) -> None:
        """Set the link transforms on ``target`` (the visualizer or an animation frame)."""
        own = self.viz.viewer
        self.viz.viewer = target
        try:
            self.viz.display(np.asarray(q, float))
        finally:
            self.viz.viewer = own


@dataclass
class _Overlay:
    """The drawings of one forceful operation."""

    index: int
    keyframe: int
    path: str
    label: str


@dataclass
class Scene:
    """What :func:`build_scene` made: node paths and robot models, for :func:`animate`."""

    vis: meshcat.Visualizer
    plan: dict[str, Any]
    problem: Problem
    robots: dict[str, _RobotView] = field(default_factory=dict)
    overlays: list[_Overlay] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)  # one node per keyframe
    camera_position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    camera_target: np.ndarray = field(default_factory=lambda: np.zeros(3))


def _material(colour: int, opacity: float = 1.0, overlay: bool = False) -> mg.Material:
    if overlay:  # drawn after the opaque scene, without depth test: always visible
        return mg.MeshPhongMaterial(color=colour, opacity=0.97, depthTest=False,
                                    depthWrite=False)
    return mg.MeshPhongMaterial(color=colour, opacity=opacity, reflectivity=0.3)


def _node(name: str) -> str:
    """A meshcat path element: no slashes."""
    return re.sub(r"[/\s]+", "_", name)


def _mat_colour(name: str) -> int:
    low = name.lower()
    for key, colour in MAT_COLOURS.items():
        if key in low:
            return colour
    return MAT_DEFAULT_COLOUR


def _shape_geometry(shape: Box | Cylinder) -> tuple[mg.Geometry, np.ndarray]:
    """A centred meshcat shape and its offset from a bottom-centre, z-up object frame."""
    height = shape_height(shape)
    offset = mtf.translation_matrix([0.0, 0.0, height / 2])
    if isinstance(shape, Cylinder):
        # meshcat cylinders have their axis along y: turn it onto z.
        return (mg.Cylinder(height, shape.radius),
                offset @ mtf.rotation_matrix(math.pi / 2, [1.0, 0.0, 0.0]))
    return mg.Box(list(shape.size)), offset


def _look_at(position: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rotation whose +z looks from ``target`` towards ``position``, +y up (world z)."""
    z = position - target
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x = x / np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _y_to(direction: np.ndarray) -> np.ndarray:
    """A rotation taking +y onto ``direction`` (a unit vector)."""
    y = np.array([0.0, 1.0, 0.0])
    d = np.asarray(direction, float)
    axis = np.cross(y, d)
    s, c = np.linalg.norm(axis), float(np.dot(y, d))
    if s < 1e-12:
        return np.eye(3) if c > 0 else rot_x(math.pi)
    return pin.exp3(axis / s * math.atan2(s, c))


# --- primitives: arrows, arcs, triads, text ---------------------------------------------------


class _Plane(mg.Geometry):
    """A ``width`` x ``height`` rectangle in the xy plane, facing +z (three.js PlaneGeometry)."""

    def __init__(self, width: float, height: float):
        super().__init__()
        self.width = width
        self.height = height

    def lower(self, object_data: Any) -> dict[str, Any]:
        return {"uuid": self.uuid, "type": "PlaneGeometry", "width": self.width,
                "height": self.height, "widthSegments": 1, "heightSegments": 1}


def _draw_arrow(vis: meshcat.Visualizer, length: float, radius: float, colour: int) -> None:
    """An arrow along +y of ``vis``'s node whose tip is at the node origin."""
    head = min(0.35 * length, 8 * radius)
    shaft = length - head
    material = _material(colour, overlay=True)
    if shaft > 1e-6:
        vis["shaft"].set_object(mg.Cylinder(shaft, radius), material)
        vis["shaft"].set_transform(mtf.translation_matrix([0.0, -head - shaft / 2, 0.0]))
    vis["head"].set_object(mg.Cylinder(head, radiusTop=0.0, radiusBottom=2.2 * radius), material)
    vis["head"].set_transform(mtf.translation_matrix([0.0, -head / 2, 0.0]))


def _arc_mesh(radius: float, tube: float, sweep: float, n: int = 48, m: int = 10
              ) -> mg.TriangularMeshGeometry:
    """A tube along a circular arc in the xy plane, from angle 0 to ``sweep`` (about +z)."""
    vertices, faces = [], []
    for i in range(n + 1):
        theta = sweep * i / n
        radial = np.array([math.cos(theta), math.sin(theta), 0.0])
        centre = radius * radial
        for j in range(m):
            phi = 2 * math.pi * j / m
            vertices.append(centre + tube * (math.cos(phi) * radial
                                             + math.sin(phi) * np.array([0.0, 0.0, 1.0])))
    for i in range(n):
        for j in range(m):
            a, b = i * m + j, i * m + (j + 1) % m
            c, d = a + m, b + m
            faces += [[a, c, b], [b, c, d]]
    return mg.TriangularMeshGeometry(np.array(vertices), np.array(faces))


def _draw_torque_arc(vis: meshcat.Visualizer, colour: int) -> None:
    """A circular arrow about +z of ``vis``'s node (right-hand rule), around its origin."""
    sweep = 1.5 * math.pi
    tube = 0.004
    material = _material(colour, overlay=True)
    vis["arc"].set_object(_arc_mesh(TORQUE_ARC_RADIUS, tube, sweep), material)
    head = 0.022
    tangent = np.array([-math.sin(sweep), math.cos(sweep), 0.0])
    tip = TORQUE_ARC_RADIUS * np.array([math.cos(sweep), math.sin(sweep), 0.0]) + head * tangent
    vis["head"].set_object(mg.Cylinder(head, radiusTop=0.0, radiusBottom=2.5 * tube), material)
    vis["head"].set_transform(homogeneous(_y_to(tangent), tip - head / 2 * tangent))
    vis["axis"].set_object(mg.Cylinder(2 * TORQUE_ARC_RADIUS, 0.0015), material)
    vis["axis"].set_transform(homogeneous(rot_x(math.pi / 2), [0.0, 0.0, 0.0]))


def _draw_triad(vis: meshcat.Visualizer, length: float = TRIAD_LENGTH) -> None:
    """x (red), y (green), z (blue) axes of ``vis``'s node."""
    radius = 0.0025
    turns = (rot_z(-math.pi / 2), np.eye(3), rot_x(math.pi / 2))  # +y onto x, y, z
    for axis, (name, turn, colour) in enumerate(zip("xyz", turns, TRIAD_COLOURS, strict=True)):
        offset = np.zeros(3)
        offset[axis] = length / 2
        vis[name].set_object(mg.Cylinder(length, radius), _material(colour, overlay=True))
        vis[name].set_transform(homogeneous(turn, offset))


def _text_png(text: str, px: int = 44) -> tuple[bytes, float]:
    """``text`` in black on a translucent white plate, as PNG bytes, and its aspect ratio."""
    from PIL import Image, ImageDraw, ImageFont  # a dependency of meshcat itself

    try:
        font: Any = ImageFont.load_default(size=px)
        scale = 1
    except (TypeError, OSError, ImportError):  # old Pillow or no FreeType: small bitmap font
        font = ImageFont.load_default()
        scale = 4
    probe = ImageDraw.Draw(Image.new("L", (1, 1)))
    left, top, right, bottom = probe.textbbox((0, 0), text, font=font)
    pad = 12 // scale + 2
    w, h = right - left + 2 * pad, bottom - top + 2 * pad
    image = Image.new("RGBA", (w, h), (255, 255, 255, 215))
    ImageDraw.Draw(image).text((pad - left, pad - top), text, font=font, fill=(20, 20, 20, 255))
    if scale != 1:
        image = image.resize((w * scale, h * scale), Image.NEAREST)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return buffer.getvalue(), w / h


def _draw_label(vis: meshcat.Visualizer, text: str, height: float = LABEL_HEIGHT) -> None:
    data, aspect = _text_png(text)
    texture = mg.ImageTexture(image=mg.PngImage(data), wrap=[1001, 1001], repeat=[1, 1])
    material = mg.MeshBasicMaterial(map=texture, transparent=True, depthTest=False,
                                    depthWrite=False)
    vis.set_object(_Plane(height * aspect, height), material)


# --- states: where everything is at a keyframe or between two -------------------------------


@dataclass
class _State:
    q: dict[str, np.ndarray]
    poses: dict[str, np.ndarray]
    openings: dict[str, float]


def _vise_opening(problem: Problem, vise: Vise, kf: dict[str, Any]) -> float:
    """Jaw gap at a keyframe: open, or the clamped object's width across the jaws."""
    held = kf.get("vises", {}).get(vise.name, {}).get("closed_on")
    if held is None:
        return vise.max_opening
    R = list_to_pose(kf["objects"][held]["pose"])[:3, :3]
    return min(jaw_width(problem.object(held), R, vise), vise.max_opening)


def _robot_paths(plan: dict[str, Any]) -> dict[str, list[np.ndarray]]:
    """Per robot, the keyframe configurations (the trajectory's, when it matches)."""
    keyframes = plan["keyframes"]
    traj = (plan.get("trajectory") or {}).get("robots") or {}
    out = {}
    for r in plan["robots"]:
        name = r["name"]
        path = traj.get(name)
        if path is None or len(path) != len(keyframes):
            path = [kf["q"][name] for kf in keyframes]
        out[name] = [np.asarray(q, float) for q in path]
    return out


def _keyframe_state(scene: Scene, k: int) -> _State:
    kf = scene.plan["keyframes"][k]
    paths = _robot_paths(scene.plan)
    return _State(
        q={r: path[k] for r, path in paths.items()},
        poses={o: list_to_pose(e["pose"]) for o, e in kf["objects"].items()},
        openings={v.name: _vise_opening(scene.problem, v, kf) for v in scene.problem.vises})


def _interpolate_pose(A: np.ndarray, B: np.ndarray, s: float) -> np.ndarray:
    dR = pin.log3(A[:3, :3].T @ B[:3, :3])
    return homogeneous(A[:3, :3] @ pin.exp3(s * dR), (1 - s) * A[:3, 3] + s * B[:3, 3])


def _close(A: np.ndarray, B: np.ndarray, tol: float = 5e-3) -> bool:
    return bool(np.linalg.norm(A[:3, 3] - B[:3, 3]) <= tol
                and np.linalg.norm(pin.log3(A[:3, :3].T @ B[:3, :3])) <= 5 * tol)


def _between(scene: Scene, k: int, s: float, start: _State, end: _State) -> _State:
    """The scene at fraction ``s`` of action ``k`` (from keyframe ``k - 1`` to ``k``).

    Joint angles are interpolated linearly. An object held by the same robot at both
    keyframes follows that robot's hand (``FK(q, grasp frame) @ relative_pose`` of keyframe
    ``k``), as does one
    being put down, when letting go where the hand ends matches its next pose; an object
    attached to another at both follows its parent; any other object's pose is interpolated
    (straight line, constant-speed rotation).
    """
    before, after = scene.plan["keyframes"][k - 1], scene.plan["keyframes"][k]
    q = {r: (1 - s) * start.q[r] + s * end.q[r] for r in start.q}
    poses: dict[str, np.ndarray] = {}

    def pose(name: str, depth: int = 0) -> np.ndarray:
        if name in poses:
            return poses[name]
        a = before["objects"][name]["attached"]
        b = after["objects"][name]["attached"]
        T = None
        if a["kind"] == "held" and a["robot"] in scene.robots:
            view = scene.robots[a["robot"]]
            same = b["kind"] == "held" and b["robot"] == a["robot"]
            relative = list_to_pose((b if same else a)["relative_pose"])
            if same or _close(view.frame(end.q[a["robot"]]) @ relative, end.poses[name]):
                T = view.frame(q[a["robot"]]) @ relative
        elif (a["kind"] == b["kind"] == "attached" and a["to"] == b["to"] and depth < 32
              and a["to"] in after["objects"]):
            T = pose(a["to"], depth + 1) @ list_to_pose(b["relative_pose"])
        if T is None:
            T = _interpolate_pose(start.poses[name], end.poses[name], s)
        poses[name] = T
        return T

    for name in after["objects"]:
        pose(name)
    openings = {v: (1 - s) * start.openings[v] + s * end.openings[v] for v in start.openings}
    return _State(q, poses, openings)


def _path_state(scene: Scene, k: int, s: float) -> _State | None:
    """The scene at fraction ``s`` of action ``k`` along the certificate's optimised path
    (the path level's segments ending at keyframe ``k``: the transit, then any forceful
    motion); None when the plan carries no path for it."""
    traj = scene.plan.get("trajectory") or {}
    segs = [g for g in traj.get("segments", []) if g.get("to") == k and g.get("samples")]
    robots = traj.get("robots") or {}
    if not segs or not robots:
        return None
    lengths = [max(len(g["samples"]) - 1, 1) for g in segs]
    t = min(max(s, 0.0), 1.0) * sum(lengths)
    seg, n = segs[-1], lengths[-1]
    for g, m in zip(segs, lengths, strict=True):
        if t <= m:
            seg, n = g, m
            break
        t -= m
    t = min(max(t, 0.0), n)
    i = min(int(t), n - 1)
    u = t - i
    idx = seg["samples"]
    j0, j1 = idx[i], idx[min(i + 1, len(idx) - 1)]
    q = {r: (1 - u) * np.asarray(path[j0], float) + u * np.asarray(path[j1], float)
         for r, path in robots.items()}
    rules = seg.get("objects", {})
    poses: dict[str, np.ndarray] = {}

    def pose(name: str, depth: int = 0) -> np.ndarray:
        if name not in poses:
            rule = rules.get(name, {})
            if "held_by" in rule and rule["held_by"] in scene.robots:
                T = scene.robots[rule["held_by"]].frame(q[rule["held_by"]]) @ list_to_pose(
                    rule["relative_pose"])
            elif "attached_to" in rule and depth < 32:
                T = pose(rule["attached_to"], depth + 1) @ list_to_pose(rule["relative_pose"])
            elif "fixed" in rule:
                T = list_to_pose(rule["fixed"])
            else:
                T = list_to_pose(scene.plan["keyframes"][k]["objects"][name]["pose"])
            poses[name] = T
        return poses[name]

    for name in scene.plan["keyframes"][k]["objects"]:
        pose(name)
    frac = t / n
    openings = {v: (1 - frac) * a + frac * b
                for v, (a, b) in seg.get("vise_openings", {}).items()}
    for v in scene.problem.vises:
        openings.setdefault(v.name, _vise_opening(scene.problem, v, scene.plan["keyframes"][k]))
    return _State(q, poses, openings)


def _apply(scene: Scene, target: Any, state: _State) -> None:
    """Put robots, objects and vise jaws of ``state`` on ``target`` (visualizer or frame)."""
    for name, view in scene.robots.items():
        view.place(target, state.q[name])
    for name, T in state.poses.items():
        target[f"{_OBJECTS}/{_node(name)}"].set_transform(T)
    for vise in scene.problem.vises:
        for part, _size, T in vise_boxes(scene.problem, vise, state.openings[vise.name]):
            target[f"{_VISES}/{_node(vise.name)}/{part}"].set_transform(T)


def _set_visible(target: Any, path: str, visible: bool) -> None:
    node = target[path]
    if isinstance(node, mca.AnimationFrameVisualizer):
        node.set_property("visible", "boolean", bool(visible))
    else:
        node.set_property("visible", bool(visible))


# --- public API -------------------------------------------------------------------------------


def _camera(problem: Problem, plan: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """A default view: target between the robots and (mostly) the objects, camera in front."""
    bases = np.array([list_to_pose(r["base"])[:3, 3] + [0.0, 0.0, 0.35] for r in plan["robots"]])
    objects = np.array([list_to_pose(e["pose"])[:3, 3]
                        for kf in (plan["keyframes"][0], plan["keyframes"][-1])
                        for e in kf["objects"].values()])
    pts = np.vstack([bases, objects])

    def centre(p: np.ndarray) -> np.ndarray:
        return 0.5 * (p.min(axis=0) + p.max(axis=0))

    target = 0.35 * centre(bases) + 0.65 * centre(objects)
    target[2] = max(0.25, min(0.45, float(target[2])))
    extent = float(np.max(pts[:, :2].max(axis=0) - pts[:, :2].min(axis=0)))
    distance = max(1.0, 1.3 * extent)
    # Look across the robots' reach: from the objects' side, 32 degrees to the right, or,
    # when the robots surround the objects, from -y.
    reach = (centre(objects) - centre(bases))[:2]
    if np.linalg.norm(reach) < 0.15:
        horizontal = np.array([0.35, -0.94])
    else:
        c, s = math.cos(-0.56), math.sin(-0.56)
        horizontal = np.array([[c, -s], [s, c]]) @ (reach / np.linalg.norm(reach))
    direction = np.array([*(horizontal / np.linalg.norm(horizontal)), 0.6])
    return target + distance * direction / np.linalg.norm(direction), target


def build_scene(plan: dict[str, Any], problem: Problem | None, vis: meshcat.Visualizer,
                keyframe: int = 0) -> Scene:
    """Draw the plan's world in ``vis`` and place it at ``keyframe``; return the :class:`Scene`.

    Robots get their visual meshes at their ``base``; objects, surfaces and vises their
    shapes; each forceful operation its force arrow, torque arc and chain-frame triads
    (hidden unless ``keyframe`` is the operation's); each keyframe a text plate with its
    action (only that of ``keyframe`` visible). Previous drawings under the same groups
    are deleted, so a live viewer can be reused. Sets the default camera, hides meshcat's
    grid and axes, and shifts ``vis``'s node so that the view target is at the origin.
    """
    if problem is None:
        problem = load_problem(plan["problem"]["file"])
    for group in (_ROBOTS, _OBJECTS, _SURFACES, _VISES, _OPS, _LABELS):
        vis[group].delete()
    scene = Scene(vis=vis, plan=plan, problem=problem)
    vis["/Grid"].set_property("visible", False)
    vis["/Axes"].set_property("visible", False)
    vis["/Background"].set_property("top_color", BACKGROUND[0])
    vis["/Background"].set_property("bottom_color", BACKGROUND[1])

    for r in plan["robots"]:
        name = r["name"]
        model, _collision, visual = load_arm_with_geometry(problem.robot(name).model,
                                                           r["finger_opening"])
        viz = MeshcatVisualizer(model, None, visual)
        viz.initViewer(viewer=vis)
        root = f"{_ROBOTS}/{_node(name)}"
        viz.loadViewerModel(rootNodeName=root)
        base = list_to_pose(r["base"])
        vis[root].set_transform(base)
        frame = r.get("grasp_frame", "panda_hand_tcp")
        scene.robots[name] = _RobotView(name, viz, model, model.createData(), base,
                                        model.getFrameId(frame))

    for s in problem.surfaces:
        colour = TABLE_COLOUR if s.kind == "table" else _mat_colour(s.name)
        node = vis[f"{_SURFACES}/{_node(s.name)}"]
        node.set_object(mg.Box([s.size[0], s.size[1], s.thickness]), _material(colour))
        node.set_transform(homogeneous(rot_z(s.yaw), np.array(s.centre)
                                       - [0.0, 0.0, s.thickness / 2]))

    for vise in problem.vises:
        for part, size, _T in vise_boxes(problem, vise, vise.max_opening):
            colour = VISE_PEDESTAL_COLOUR if part == "pedestal" else VISE_JAW_COLOUR
            vis[f"{_VISES}/{_node(vise.name)}/{part}"].set_object(
                mg.Box([float(x) for x in size]), _material(colour))

    for obj in problem.objects:
        geometry, offset = _shape_geometry(obj.shape)
        node = vis[f"{_OBJECTS}/{_node(obj.name)}/shape"]
        node.set_object(geometry, _material(OBJECT_COLOURS.get(obj.kind, OBJECT_DEFAULT_COLOUR)))
        node.set_transform(offset)

    _draw_operations(scene)
    position, target = _camera(problem, plan)
    scene.camera_position, scene.camera_target = position, target
    # meshcat's orbit camera always looks at the world origin (translating /Cameras/default
    # moves the camera, not its target), so the scene is shifted to put the target there.
    vis.set_transform(mtf.translation_matrix(-target))
    vis["/Cameras/default"].set_transform(np.eye(4))
    d = position - target
    vis["/Cameras/default/rotated/<object>"].set_property("position", [d[0], d[2], -d[1]])

    n = len(plan["keyframes"])
    # The action plates float near the top of the default view, 0.8 m from the camera.
    R = _look_at(position, target)
    label_centre = position - 0.8 * R[:, 2] + 0.46 * R[:, 1]
    R = _look_at(position, label_centre)
    for k, kf in enumerate(plan["keyframes"]):
        text = "initial scene" if k == 0 else f"{k}/{n - 1}  {kf['action']}"
        path = f"{_LABELS}/k{k}"
        _draw_label(vis[path], text)
        vis[path].set_transform(homogeneous(R, label_centre))
        scene.labels.append(path)
    set_keyframe(scene, keyframe)
    return scene


def _force_scale(plan: dict[str, Any]) -> float:
    """1 cm per N, adjusted per plan so that its largest force arrow is 10 to 30 cm long."""
    forces = [np.linalg.norm(op["exerted_wrench_world"][:3])
              for op in plan.get("forceful_operations", [])]
    largest = max(forces, default=0.0)
    if largest <= MIN_FORCE:
        return FORCE_SCALE
    return float(np.clip(FORCE_SCALE, MIN_ARROW_LENGTH / largest, MAX_ARROW_LENGTH / largest))


def _draw_operations(scene: Scene) -> None:
    """Force arrow, torque arc and chain-frame triads per forceful operation (hidden)."""
    vis, plan = scene.vis, scene.plan
    scale = _force_scale(plan)
    per_keyframe: dict[int, int] = {}
    for i, op in enumerate(plan.get("forceful_operations", [])):
        k = int(op["keyframe"])
        slot = per_keyframe.get(k, 0)
        per_keyframe[k] = slot + 1
        force_colour, torque_colour = OPERATION_COLOURS[slot % len(OPERATION_COLOURS)]
        path = f"{_OPS}/op{i}"
        node = vis[path]
        origin = list_to_pose(op["task_frame"])[:3, 3]
        wrench = np.asarray(op["exerted_wrench_world"], float)
        force = wrench[:3]
        torque = wrench[3:] - np.cross(origin, force)  # about the task frame origin
        f = float(np.linalg.norm(force))
        if f > MIN_FORCE:
            node["force"].set_transform(homogeneous(_y_to(force / f), origin))
            _draw_arrow(node["force"], max(scale * f, 0.02), 0.005, force_colour)
        t = float(np.linalg.norm(torque))
        if t > MIN_TORQUE:
            R = _y_to(torque / t) @ rot_x(-math.pi / 2)  # arc axis (+z) along the torque
            node["torque"].set_transform(homogeneous(R, origin))
            _draw_torque_arc(node["torque"], torque_colour)
        seen: list[np.ndarray] = []
        for j, joint in enumerate(op.get("chain", [])):
            T = list_to_pose(joint["frame"])
            if any(_close(T, S, 1e-4) for S in seen):
                continue
            seen.append(T)
            triad = node[f"frames/{j}_{_node(joint['name'])}"]
            _draw_triad(triad)
            triad.set_transform(T)
        scene.overlays.append(_Overlay(i, k, path, op.get("operation", "")))


def set_keyframe(scene: Scene, keyframe: int) -> None:
    """Show the scene at a keyframe: poses, vise jaws, its action label and its operations."""
    n = len(scene.plan["keyframes"])
    if not -n <= keyframe < n:
        raise IndexError(f"keyframe {keyframe} out of range: the plan has {n} keyframes")
    keyframe %= n
    _apply(scene, scene.vis, _keyframe_state(scene, keyframe))
    for k, path in enumerate(scene.labels):
        _set_visible(scene.vis, path, k == keyframe)
    for overlay in scene.overlays:
        _set_visible(scene.vis, overlay.path, overlay.keyframe == keyframe)


def animate(plan: dict[str, Any], problem: Problem | None, vis: meshcat.Visualizer,
            fps: int = 30, seconds_per_action: float = 1.5, scene: Scene | None = None
            ) -> mca.Animation:
    """Build the scene in ``vis`` (unless ``scene`` is given) and animate the plan.

    Each action takes ``seconds_per_action``: the first ``MOTION_FRACTION`` of it moves from
    the previous keyframe to the action's keyframe along the certificate's optimised path
    (:func:`_path_state`; a plan without one interpolates, see :func:`_between`), the rest
    holds it. The action's label is shown for its whole time; each forceful
    operation's arrow, arc and triads from ``OVERLAY_FROM`` of its action's motion to the end
    of the action. Call ``vis.set_animation(anim)`` to play it.
    """
    if scene is None:
        scene = build_scene(plan, problem, vis)
    if fps <= 0 or seconds_per_action <= 0:
        raise ValueError("fps and seconds_per_action must be positive")
    anim = mca.Animation(default_framerate=fps)
    n = len(plan["keyframes"])
    per_action = max(2, round(seconds_per_action * fps))
    motion = max(1, round(MOTION_FRACTION * per_action))
    states = [_keyframe_state(scene, k) for k in range(n)]
    if n == 1:
        with anim.at_frame(vis, 0) as frame:
            _apply(scene, frame, states[0])
        return anim
    total = (n - 1) * per_action
    for f in range(total + 1):
        k = min(f // per_action, n - 2) + 1
        s = min(1.0, (f - (k - 1) * per_action) / motion)
        state = _path_state(scene, k, s)
        if state is None:
            state = states[k] if s >= 1.0 else _between(scene, k, s, states[k - 1], states[k])
        with anim.at_frame(vis, f) as frame:
            _apply(scene, frame, state)
    # Visibility: keys at the changes only (boolean tracks hold their value until the next).
    overlay_on = round(OVERLAY_FROM * motion)
    windows = [(path, k, (k - 1) * per_action) for k, path in enumerate(scene.labels)]
    windows += [(o.path, o.keyframe, (o.keyframe - 1) * per_action + overlay_on)
                for o in scene.overlays]
    for path, k, on in windows:
        keys = {0: False}
        if k >= 1:
            keys[on] = True
            keys[k * per_action] = k == n - 1  # the last action stays shown at the end
        for f, visible in sorted(keys.items()):
            with anim.at_frame(vis, f) as frame:
                _set_visible(frame, path, visible)
    return anim


@contextlib.contextmanager
def _private_visualizer() -> Iterator[meshcat.Visualizer]:
    """A meshcat server of our own on 127.0.0.1, stopped (by its process) afterwards."""
    with contextlib.redirect_stdout(io.StringIO()):  # meshcat prints its URL
        vis = meshcat.Visualizer()
    try:
        yield vis
    finally:
        window = vis.window
        window.zmq_socket.close(linger=0)
        proc = getattr(window, "server_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def _write(path: str | os.PathLike[str], html: str) -> pathlib.Path:
    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(html, encoding="utf-8")
    return out


_COMMAND = re.compile(r"data:application/octet-binary;base64,")
_AUTOPLAY = """<script>
// lgpforce: once every scene command above has been handled (meshcat handles them
// asynchronously, and a short animation started earlier could end before the meshes are in),
// play the animation; or, for a page address ending in #keyframe=K, show keyframe K still.
(function () {
  var total = %(total)d, handled = 0, times = %(times)s;
  var handle = viewer.handle_command_bytearray.bind(viewer);
  function start() {
    var animator = viewer.animator, match = /keyframe=(-?[0-9]+)/.exec(location.hash);
    if (match === null) { animator.reset(); animator.play(); return; }
    var k = parseInt(match[1], 10);
    if (k < 0) { k += times.length; }
    k = Math.max(0, Math.min(times.length - 1, k));
    animator.actions.forEach(function (action) { action.play(); });
    animator.seek(times[k]);
  }
  viewer.handle_command_bytearray = function (bytes) {
    try { handle(bytes); } finally {
      handled += 1;
      if (handled === total) { start(); }
    }
  };
})();
</script>
</body>"""


def _keyframe_times(n: int, fps: int, seconds_per_action: float) -> list[float]:
    """Animation time [s] showing each keyframe: the end of its action's hold (0 for 0)."""
    per_action = max(2, round(seconds_per_action * fps))
    times = [0.0]
    for k in range(1, n):
        frame = k * per_action if k == n - 1 else k * per_action - 1
        times.append(frame / fps)
    return times


def write_html(plan: dict[str, Any], problem: Problem | None, path: str | os.PathLike[str],
               fps: int = 30, seconds_per_action: float = 1.5) -> pathlib.Path:
    """Write the animated plan as one self-contained HTML file (no network needed to view).

    The file inlines meshcat's viewer (three.js included), the robot meshes and the
    animation, which plays once when the page has loaded (the "Animations" panel of "Open
    Controls" replays and scrubs it). Opened as ``plan.html#keyframe=K`` it shows keyframe
    ``K`` still instead (negative ``K`` counts from the end), with that action's label and
    operation drawings. ``problem`` defaults to the plan's problem file. Returns the path.
    """
    if problem is None:
        problem = load_problem(plan["problem"]["file"])

    def page(play: bool) -> str:
        with _private_visualizer() as vis:
            scene = build_scene(plan, problem, vis)
            anim = animate(plan, problem, vis, fps=fps, seconds_per_action=seconds_per_action,
                           scene=scene)
            vis.set_animation(anim, play=play, repetitions=1)
            return vis.static_html()

    html = page(play=False)
    if html.count("</body>") == 1 and "viewer.handle_command_bytearray" in html:
        times = _keyframe_times(len(plan["keyframes"]), fps, seconds_per_action)
        html = html.replace("</body>", _AUTOPLAY % {"total": len(_COMMAND.findall(html)),
                                                   "times": json.dumps(times)})
    else:  # not the page layout we know: let meshcat start the animation itself
        html = page(play=True)
    return _write(path, html)


_LIVE: list[meshcat.Visualizer] = []  # live viewers of show(), until stop_live_viewers()


def show(plan: dict[str, Any], problem: Problem | None = None, open_browser: bool = False,
         fps: int = 30, seconds_per_action: float = 1.5) -> str:
    """Serve the animated plan on a live meshcat viewer (127.0.0.1) and return its URL.

    Does not block: the meshcat server runs as a child process until
    :func:`stop_live_viewers` or the end of this Python process, so a script should wait
    (e.g. ``input()``) while the page is looked at.
    """
    if problem is None:
        problem = load_problem(plan["problem"]["file"])
    with contextlib.redirect_stdout(io.StringIO()):
        vis = meshcat.Visualizer()
    _LIVE.append(vis)
    scene = build_scene(plan, problem, vis)
    anim = animate(plan, problem, vis, fps=fps, seconds_per_action=seconds_per_action,
                   scene=scene)
    vis.set_animation(anim, play=True, repetitions=1)
    if open_browser:
        vis.open()
    return vis.url()


def stop_live_viewers() -> None:
    """Stop the meshcat servers started by :func:`show`."""
    while _LIVE:
        window = _LIVE.pop().window
        window.zmq_socket.close(linger=0)
        proc = getattr(window, "server_proc", None)
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


#: Chromium flags for an offline render (no network, throw-away profile). WebGL is asked of
#: SwiftShader explicitly: the implicit software fallback is deprecated (Chromium warns); the
#: page is our own, so its "unsafe" label does not matter here.
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-logging=stderr", "--v=0", "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
)


def screenshot(html: str | os.PathLike[str], png: str | os.PathLike[str],
               chromium: str | None = None, budget_ms: int = 8000,
               size: tuple[int, int] = (1024, 768), timeout: float = 45.0,
               attempts: int = 2, keyframe: int | None = None) -> str:
    """Render an HTML file with headless Chromium into ``png``; return Chromium's stderr.

    ``budget_ms`` of virtual time pass before the picture is taken (the page's timers and
    animations run that long). ``keyframe`` opens a :func:`write_html` page at
    ``#keyframe=K``: that keyframe, still (rendering a playing animation frame by frame in
    software takes Chromium long). Each attempt runs in a fresh temporary profile and is killed,
    with its child processes, after ``timeout`` seconds. Raises ``FileNotFoundError`` without
    a Chromium (default: ``chromium`` on the PATH, else ``/usr/bin/chromium``) and
    ``RuntimeError`` when no attempt produced the picture.
    """
    import shutil
    import signal
    import subprocess
    import tempfile

    exe = chromium or shutil.which("chromium") or "/usr/bin/chromium"
    if not os.path.isfile(exe):
        raise FileNotFoundError(f"no Chromium at {exe} (Debian: apt-get install -y chromium)")
    html_path, png_path = pathlib.Path(html).resolve(), pathlib.Path(png).resolve()
    url = html_path.as_uri() + ("" if keyframe is None else f"#keyframe={int(keyframe)}")
    png_path.parent.mkdir(parents=True, exist_ok=True)
    logs = []
    for _attempt in range(max(1, attempts)):
        png_path.unlink(missing_ok=True)
        with tempfile.TemporaryDirectory(prefix="lgpforce-chromium-") as profile:
            args = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}",
                    f"--virtual-time-budget={int(budget_ms)}", f"--screenshot={png_path}",
                    f"--window-size={size[0]},{size[1]}", url]
            proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    start_new_session=True)
            try:
                _out, err = proc.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)  # Chromium and its helpers, ours only
                _out, err = proc.communicate()
                logs.append(err.decode("utf-8", "replace") + f"\n[timed out after {timeout} s]")
                continue
        log = err.decode("utf-8", "replace")
        if proc.returncode == 0 and png_path.is_file() and png_path.stat().st_size > 0:
            return log
        logs.append(log + f"\n[exit code {proc.returncode}]")
    raise RuntimeError(f"Chromium made no screenshot of {html_path}:\n" + logs[-1][-4000:])
