"""Open-loop validation of a plan in MuJoCo: does each forceful kinematic chain hold?

A **reduced** simulation per operator (a keyframe whose chains the certificate lists), built from
the problem file (masses, friction, geometry: the physical truth) and the plan (poses,
configurations, wrenches):

* the acted-on object and everything attached to it is one free rigid body with the problem's
  masses; objects resting on it (weights) are free bodies too; surfaces are fixed boxes;
* every frictional joint of the chain is a real MuJoCo contact, declared as an explicit contact
  pair with the joint's own friction: a **circular patch** (a round object on a surface, a grasp
  pad, a vise jaw, a palm or fingertip, a tool tip) is *one* contact at the patch centre with
  ``condim=6`` and MuJoCo's elliptic cone, friction ``[mu, mu, 0.6 r mu, r, r]`` -- tangential
  ``mu``, torsional ``0.6 r mu`` (MuJoCo's torsional coefficient is a length: the torque limit
  per unit normal force, ``k mu`` of our limit surface with ``k = 0.6 r``), rolling ``r`` (a disc
  tips about its rim at ``r N``). MuJoCo's elliptic cone
  ``sum_i (f_i / mu_i)^2 <= N^2`` is then exactly the limit surface of ``lgpforce.mechanics``
  in the friction subspace. A **box on a surface** is the box itself on the surface box
  (MuJoCo's box-box collider: corner contacts, ``condim=3``), like the corner-patch model;
* grasps and vise jaws press with their normal force: each pad is a small body on a slide joint
  with a preloaded spring (force ``N`` at the contact, 1e4 N/m after it, so a load along the
  closing axis shifts the pads a fraction of a millimetre, like a stiff gripper);
* a second arm that holds the object is a **fixed hand** at its grasp frame with two such pads
  (its joint torques are checked with its measured pad wrench, ``J^T w + g`` from MuJoCo's own
  Panda model built from the same URDF);
* the acting robot is a **free hand** (gravity compensated) with its contact pad, grasp pads or
  the grasped tool (a free body held by pads; a spanner or knife transmits its wrench to the
  object through a weld at the task point, a pusher through its tip pad), driven by the planned
  exerted wrench (``drive="wrench"``: the task part scaled by the sample's factor, the extra
  push as planned; the tool's weight compensated as a Franka load) or by the exported
  Cartesian impedance program (``drive="impedance"``, :mod:`lgpforce.execution`).

An operator **holds** when, over the hold window, the fixtured and carried objects stay within
``position_tol`` / ``angle_tol`` of where they settled, the hand does not slip on what it touches
(nor a tool in it), and every robot's joint torques stay within their limits. The task outcome
is as far as the model goes: the planned wrench reached the acted object while it stayed still.
:func:`simulate` runs the nominal plan and ``perturb`` samples of the robustness model (friction
``+-0.1`` per joint, task wrench ``x U[0.5, 1.5]`` per operation, contact offsets on the circular
pads) and reports the simulated success rate beside the certificate's ``P``. The choices and
their limits are in ``docs/execution.md``.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from lgpforce import mechanics as mech
from lgpforce.outputs import write_text
from lgpforce.problem import Box, Cylinder, Problem, shape_height
from lgpforce.robust import Perturbation, edge_distance, wilson_interval
from lgpforce.spatial import cross3, inverse, list_to_pose, rot_z

__all__ = [
    "OperatorResult",
    "SimOptions",
    "SimulationReport",
    "arm_statics",
    "cmd_simulate",
    "scene_xml",
    "simulate",
    "simulate_operator",
    "track_trajectory",
]

FRICTION_KINDS = ("grasp", "robot_contact", "vise", "surface_round", "patch")


@dataclass(frozen=True)
class SimOptions:
    """Simulation settings (defaults documented in ``docs/execution.md``)."""

    timestep: float = 0.001
    settle: float = 0.2  # s under gravity and pad preloads before any task wrench
    ramp: float = 0.2  # s to ramp each operation's wrench in
    hold: float = 0.6  # s at the full wrench: the window the verdict looks at
    position_tol: float = 0.002  # m
    angle_tol: float = math.radians(1.0)  # rad
    wrench_tol: float = 0.1  # relative: the delivered vs the commanded wrench
    # every contact's solref = (-stiffness, -damping): MuJoCo's direct (mass-independent)
    # reference-acceleration coefficients, 1/s^2 and 1/s; sub-millimetre penetrations here
    contact_stiffness: float = 2e5
    contact_damping: float = 1e3
    pad_spring: float = 1e4  # N/m of a pad's preloaded spring
    pad_damping: float = 1000.0  # N*s/m of a pad's slide joint
    pad_radius: float = 0.01  # m: radius of the contact spheres (geometry only)
    object_mu: float = 0.5  # object-on-object contacts (the planner's generic value)
    noslip_iterations: int = 20
    check_every: int = 5  # steps between pose checks and wrench samples in the hold window
    drive: str = "wrench"  # or "impedance": the exported setpoints drive the hand
    hold_stiffness: tuple[float, float] = (100.0, 0.5)  # N/m, N*m/rad: see ``hold``
    hold_damping: tuple[float, float] = (20.0, 0.05)  # N*s/m, N*m*s/rad
    hold_joints: bool = True  # the hold as joint springs/dampers (else an explicit wrench)
    acting_grasp: str = "pads"  # or "weld": the acting hand's grasp rigid (fixturing alone)


# --- small geometry helpers ----------------------------------------------------------------


def _mjquat(R: np.ndarray) -> list[float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q.tolist()


def _rotvec(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R) - 1.0) / 2.0
    angle = math.acos(max(-1.0, min(1.0, c)))
    if angle < 1e-9:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = np.linalg.norm(v)
    if s < 1e-12:  # 180 degrees
        w, V = np.linalg.eigh((R + R.T) / 2)
        return angle * V[:, np.argmax(w)]
    return angle * v / s


def _pose_delta(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (rad) between two poses."""
    dR = A[:3, :3].T @ B[:3, :3]
    return (float(np.linalg.norm(B[:3, 3] - A[:3, 3])),
            float(np.linalg.norm(_rotvec(dR))))


def _body_pose(d: mujoco.MjData, bid: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = d.xmat[bid].reshape(3, 3)
    T[:3, 3] = d.xpos[bid]
    return T


def _solid_inertia(shape: Box | Cylinder, mass: float) -> np.ndarray:
    if isinstance(shape, Cylinder):
        r, h = shape.radius, shape.height
        ixx = mass * (3 * r * r + h * h) / 12
        return np.diag([ixx, ixx, mass * r * r / 2])
    a, b, c = shape.size
    return np.diag([mass * (b * b + c * c), mass * (a * a + c * c), mass * (a * a + b * b)]) / 12


def _extent(shape: Box | Cylinder, T_obj: np.ndarray, axis: np.ndarray) -> float:
    """Width of an upright object (or any box) along a world direction."""
    local = T_obj[:3, :3].T @ axis
    if isinstance(shape, Cylinder):
        radial = math.hypot(local[0], local[1])
        return 2 * shape.radius * radial + shape.height * abs(local[2])
    return float(np.abs(local) @ np.array(shape.size))


# --- the Panda in MuJoCo (statics and the exported scene) -----------------------------------


@functools.lru_cache(maxsize=4)
def _panda_xml(finger_opening: float) -> str:
    """The example-robot-data Panda URDF as MuJoCo reads it: visual (.dae) meshes dropped, the
    collision STL meshes by absolute path, the fingers fixed at ``finger_opening``."""
    from lgpforce.robots import example_robot_data_share, robot_urdf

    text = robot_urdf("panda").read_text()
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    text = text.replace("package://", str(example_robot_data_share()) + "/")

    def lock(m: re.Match) -> str:
        sign = 1.0 if m.group(1) == "1" else -1.0
        body = m.group(2).replace('xyz="0 0 0.0584"',
                                  f'xyz="0 {sign * finger_opening:.6g} 0.0584"')
        return f'<joint name="panda_finger_joint{m.group(1)}" type="fixed">{body}</joint>'

    text = re.sub(r'<joint name="panda_finger_joint(\d)" type="prismatic">(.*?)</joint>', lock,
                  text, flags=re.S)
    return text


#: The TCP (panda_hand_tcp) in panda_link7: link8 at z 0.107, the hand at -45 deg about z,
#: the TCP 0.1034 further along z (the URDF's fixed joints, fused into link7 by MuJoCo).
_TCP_IN_LINK7 = (np.array([0.0, 0.0, 0.107 + 0.1034]), rot_z(-math.pi / 4))


def _panda_spec(finger_opening: float) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_string(_panda_xml(finger_opening))
    site = spec.body("panda_link7").add_site()
    site.name = "tcp"
    site.pos = _TCP_IN_LINK7[0].tolist()
    site.quat = _mjquat(_TCP_IN_LINK7[1])
    return spec


@functools.lru_cache(maxsize=4)
def _panda_model(finger_opening: float) -> mujoco.MjModel:
    return _panda_spec(finger_opening).compile()


def arm_statics(finger_opening: float, q: np.ndarray, base: np.ndarray,
                wrench_world: np.ndarray) -> np.ndarray:
    """Joint torques ``J^T w + g(q)`` of a Panda (MuJoCo's model of the URDF) that exerts the
    world wrench ``wrench_world`` (about the world origin) at its TCP."""
    m = _panda_model(float(finger_opening))
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    R_b, p_b = base[:3, :3], base[:3, 3]
    tcp_w = R_b @ d.site_xpos[0] + p_b
    f = np.asarray(wrench_world[:3], float)
    tau_tcp = np.asarray(wrench_world[3:], float) - cross3(tcp_w, f)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, 0)
    # base axes: the model stands at the origin
    f_b, t_b = R_b.T @ f, R_b.T @ tau_tcp
    return jp.T @ f_b + jr.T @ t_b + d.qfrc_bias  # qfrc_bias = gravity at zero velocity


# --- the parameters of one run ---------------------------------------------------------------


@dataclass
class Sample:
    """One parameter set: friction changes per chain joint, task wrench factor per operation,
    tangential contact offsets per circular joint (all zero / one nominally)."""

    friction: dict[str, float] = field(default_factory=dict)
    scale: dict[int, float] = field(default_factory=dict)
    offset: dict[str, np.ndarray] = field(default_factory=dict)


def draw_samples(joints: list[dict[str, Any]], ops: list[int], model: Perturbation, n: int,
                 rng: np.random.Generator) -> list[Sample]:
    """``n`` parameter sets of the robustness model for the given chain joints and operations."""
    out = []
    for _ in range(n):
        s = Sample()
        for i in ops:
            s.scale[i] = float(rng.uniform(*model.wrench_scale))
        for j in joints:
            if j["type"] not in FRICTION_KINDS:
                continue
            s.friction[j["name"]] = float(rng.uniform(-model.friction, model.friction))
            if j["type"] != "patch":
                a = model.offset(j["type"])
                s.offset[j["name"]] = rng.uniform(-a, a, 2)
        out.append(s)
    return out


# --- scene construction ----------------------------------------------------------------------


@dataclass
class _Pad:
    """A contact declared as a pair: which chain joint it models and how to read it."""

    geom: str
    other: str
    joint: str | None
    role: str  # "support", "fixture", "effector", "tool_grasp", "tip", "carry"
    robot: str | None = None


@dataclass
class _Built:
    spec: mujoco.MjSpec
    roots: list[str]  # simulated free objects (acted and carried roots, tools, weights)
    acted: list[str]  # roots an operation acts on (must stay still)
    carried: list[str]  # roots a static hand carries (must not slip)
    tools: dict[str, str]  # tool -> acting robot
    hands: dict[str, str]  # hand body -> robot
    effectors: dict[str, tuple[str, str]]  # robot -> (E body, what its pads touch)
    pads: list[_Pad]
    welds: list[tuple[str, str]]
    geom_body: dict[str, str]  # geom name -> object/hand name
    tool_load: dict[str, np.ndarray]  # robot -> world wrench of its tool's weight compensation
    press: list[np.ndarray]  # world wrenches of robots pressing (applied on the pressed body)
    press_body: list[str]
    notes: list[str]
    measurable: set[str]  # robots whose wrench on the acted object passes through pad contacts
    line_shift: dict[str, np.ndarray]  # robot -> world shift of its pushing force's line


class _SceneBuilder:
    """Builds the reduced MuJoCo scene of one operator (keyframe) for one parameter sample."""

    def __init__(self, ctx: _Ctx, k: int, sample: Sample, options: SimOptions):
        self.ctx, self.k, self.sample, self.o = ctx, k, sample, options
        self.spec = mujoco.MjSpec()
        sp = self.spec
        sp.option.timestep = options.timestep
        sp.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        sp.option.noslip_iterations = options.noslip_iterations
        sp.option.gravity = [0.0, 0.0, -ctx.problem.gravity]
        self.solref = [-options.contact_stiffness, -options.contact_damping]
        self.pads: list[_Pad] = []
        self.geom_body: dict[str, str] = {}
        self.bodies: dict[str, Any] = {}
        self.notes: list[str] = []
        self.welds: list[tuple[str, str]] = []
        self._static: set[str] = set()

    # objects -------------------------------------------------------------------------------

    def assembly(self, name: str) -> list[str]:
        kf = self.ctx.kf(self.k)["objects"]
        out = [name]
        for child, e in kf.items():
            a = e["attached"]
            if a["kind"] == "attached" and a["to"] == name:
                out += self.assembly(child)
        return out

    def add_object(self, root: str) -> Any:
        """A free body for ``root`` and its attached parts (explicit inertia from the problem)."""
        if root in self.bodies:
            return self.bodies[root]
        problem = self.ctx.problem
        T_root = self.ctx.pose(self.k, root)
        body = self.spec.worldbody.add_body(name=f"obj/{root}", pos=T_root[:3, 3].tolist(),
                                            quat=_mjquat(T_root[:3, :3]))
        body.add_freejoint(name=f"free/{root}")
        masses, coms, inertias = [], [], []
        for part in self.assembly(root):
            obj = problem.object(part)
            T = inverse(T_root) @ self.ctx.pose(self.k, part)
            h = shape_height(obj.shape)
            centre = T[:3, :3] @ np.array([0.0, 0.0, h / 2]) + T[:3, 3]
            g = body.add_geom(name=f"part/{part}", pos=centre.tolist(),
                              quat=_mjquat(T[:3, :3]), contype=0, conaffinity=0, mass=0.0,
                              rgba=[0.6, 0.6, 0.8, 1.0])
            if isinstance(obj.shape, Cylinder):
                g.type = mujoco.mjtGeom.mjGEOM_CYLINDER
                g.size = [obj.shape.radius, h / 2, 0.0]
            else:
                g.type = mujoco.mjtGeom.mjGEOM_BOX
                g.size = [v / 2 for v in obj.shape.size]
            self.geom_body[f"part/{part}"] = root
            m = max(obj.mass, 1e-4)
            masses.append(m)
            coms.append(T[:3, :3] @ obj.centre_of_mass() + T[:3, 3])
            I_c = T[:3, :3] @ _solid_inertia(obj.shape, m) @ T[:3, :3].T
            inertias.append((I_c, centre))
        M = float(sum(masses))
        c = sum(m * p for m, p in zip(masses, coms, strict=True)) / M
        inertia = np.zeros((3, 3))
        for m, (I_c, centre) in zip(masses, inertias, strict=True):
            r = centre - c
            inertia += I_c + m * (r @ r * np.eye(3) - np.outer(r, r))
        w, V = np.linalg.eigh(inertia)
        if np.linalg.det(V) < 0:
            V[:, 0] = -V[:, 0]
        body.explicitinertial = True
        body.mass = M
        body.ipos = c.tolist()
        body.iquat = _mjquat(V)
        body.inertia = np.maximum(w, 1e-7).tolist()
        self.bodies[root] = body
        return body

    def part_geom(self, part: str) -> str:
        return f"part/{part}"

    # contacts -------------------------------------------------------------------------------

    def pair(self, g1: str, g2: str, mu: float, r: float | None, pad: _Pad,
             condim: int | None = None) -> None:
        mu = max(mu, 0.0)
        if r is None:
            cd = condim or 3
            fr = [mu, mu, 0.0, 0.0, 0.0]
        else:
            cd = condim or 6
            fr = [mu, mu, 0.6 * r * mu, r, r]
        p = self.spec.add_pair(geomname1=g1, geomname2=g2, condim=cd, friction=fr,
                               solref=self.solref)
        p.name = f"pair/{len(self.pads)}"
        self.pads.append(pad)

    def mu_of(self, joint: dict[str, Any] | None, base: float) -> float:
        if joint is None:
            return base
        return base + self.sample.friction.get(joint["name"], 0.0)

    def radius_of(self, joint: dict[str, Any], r: float, body: str | None) -> tuple[float,
                                                                                   np.ndarray]:
        """Contact radius after the sample's offset (the robustness model's recomputation) and
        the offset itself (tangent x, z of the joint frame)."""
        delta = self.sample.offset.get(joint["name"], np.zeros(2))
        if body is None or not np.any(delta):
            return r, delta
        F = list_to_pose(joint["frame"])
        e = edge_distance(self.ctx.problem.object(body).shape, self.ctx.pose(self.k, body), F)
        return float(max(min(r, max(e, r) - np.linalg.norm(delta)), 1e-5)), delta

    def support(self, root: str, on: str, joint: dict[str, Any] | None) -> None:
        """``root`` rests on ``on`` (a surface, the vise floor or another simulated object)."""
        problem = self.ctx.problem
        obj = problem.object(root)
        surf = next((s for s in problem.surfaces if s.name == on), None)
        vise = next((v for v in problem.vises if v.name == on), None)
        condim = None
        if surf is not None:
            gname = self.static_box(f"surface/{on}", [surf.size[0] / 2, surf.size[1] / 2,
                                                      surf.thickness / 2],
                                    np.array([*surf.centre[:2], surf.centre[2]
                                              - surf.thickness / 2]), rot_z(surf.yaw))
            mu = surf.mu
        elif vise is not None:
            floor = vise.centre[2] - vise.jaw_height / 2
            gname = self.static_box(f"vise/{on}/floor", [0.1, vise.max_opening, 0.005],
                                    np.array([*vise.centre[:2], floor - 0.005]), rot_z(vise.yaw))
            mu, condim = 0.0, 1  # the floor carries the load but no friction is credited
        elif any(on in self.assembly(b) for b in self.bodies):
            gname = self.part_geom(on)
            mu = self.o.object_mu
        else:
            self.notes.append(f"{root} rests on {on}, which is not simulated: left out")
            return
        mu = self.mu_of(joint, mu) if condim is None else 0.0
        if isinstance(obj.shape, Cylinder):
            r = obj.shape.radius
            delta = np.zeros(2)
            if joint is not None and joint["type"] == "surface_round":
                # a flat base carries its load where the load line meets it, so the offset of a
                # support contact is not a place: it only shrinks the pad (robustness model)
                r, _delta = self.radius_of(joint, joint["parameters"]["r"], root)
            rho = min(self.o.pad_radius * 2, obj.shape.radius)
            self.bodies[root].add_geom(
                name=f"foot/{root}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[rho, 0, 0],
                pos=[float(delta[0]), float(-delta[1]), rho], contype=0, conaffinity=0,
                mass=0.0, rgba=[0.9, 0.3, 0.3, 0.5])
            self.geom_body[f"foot/{root}"] = root
            self.pair(f"foot/{root}", gname, mu, r, _Pad(f"foot/{root}", gname,
                                                         joint["name"] if joint else None,
                                                         "support"), condim)
        else:
            self.pair(self.part_geom(root), gname, mu, None,
                      _Pad(self.part_geom(root), gname, joint["name"] if joint else None,
                           "support"), condim)

    def static_box(self, name: str, half: list[float], centre: np.ndarray,
                   R: np.ndarray) -> str:
        if name not in self._static:
            self.spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                                         pos=centre.tolist(), quat=_mjquat(R), contype=0,
                                         conaffinity=0, rgba=[0.5, 0.5, 0.45, 1.0])
            self._static.add(name)
        return name

    def pads_on(self, parent: Any, prefix: str, F_world: np.ndarray, T_parent: np.ndarray,
                width: float, normal_force: float, target_geom: str, mu: float, r: float,
                delta: np.ndarray, pad: _Pad) -> None:
        """Two preloaded pads at ``F_world`` +- width/2 along its y axis, pressing ``N`` each on
        ``target_geom``; the pad bodies are children of ``parent`` (pose ``T_parent``)."""
        rho = self.o.pad_radius
        F = inverse(T_parent) @ F_world
        R, o = F[:3, :3], F[:3, 3]
        tangent = R[:, 0] * delta[0] + R[:, 2] * delta[1]
        k = self.o.pad_spring
        preload = normal_force / k + normal_force / self.o.contact_stiffness
        for side in (1.0, -1.0):
            y = side * R[:, 1]
            centre = o + tangent + (width / 2 + rho) * y
            b = parent.add_body(name=f"{prefix}/pad{'+' if side > 0 else '-'}",
                                pos=centre.tolist(), gravcomp=1.0)
            b.add_joint(name=f"{prefix}/slide{'+' if side > 0 else '-'}",
                        type=mujoco.mjtJoint.mjJNT_SLIDE, axis=(-y).tolist(), stiffness=k,
                        springref=preload, damping=self.o.pad_damping)
            gname = f"{prefix}/pad{'+' if side > 0 else '-'}"
            b.add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[rho, 0, 0],
                       mass=0.05, contype=0, conaffinity=0, rgba=[0.2, 0.7, 0.2, 1.0])
            self.geom_body[gname] = prefix
            self.pair(gname, target_geom, mu, r, replace(pad, geom=gname, other=target_geom))


@dataclass
class _Ctx:
    plan: dict[str, Any]
    problem: Problem

    def kf(self, k: int) -> dict[str, Any]:
        return self.plan["keyframes"][k]

    def pose(self, k: int, name: str) -> np.ndarray:
        return list_to_pose(self.plan["keyframes"][k]["objects"][name]["pose"])

    def q(self, k: int, robot: str) -> np.ndarray:
        return np.asarray(self.plan["keyframes"][k]["q"][robot], float)

    def robot_entry(self, name: str) -> dict[str, Any]:
        return next(r for r in self.plan["robots"] if r["name"] == name)

    def held_by(self, k: int, robot: str) -> list[str]:
        return [n for n, e in self.kf(k)["objects"].items()
                if e["attached"]["kind"] == "held" and e["attached"]["robot"] == robot]

    def root(self, k: int, name: str) -> str:
        """The root of ``name``'s attachment chain at keyframe ``k`` (a cap on its bottle until
        it is removed)."""
        seen = {name}
        while True:
            a = self.kf(k)["objects"][name]["attached"]
            if a["kind"] != "attached" or a["to"] in seen:
                return name
            name = a["to"]
            seen.add(name)


def _true_mu(problem: Problem, joint: dict[str, Any], support: str | None = None) -> float:
    """The friction of a chain joint from the problem file (the simulation's physical truth)."""
    kind, name = joint["type"], joint["name"]
    try:
        if kind == "grasp":
            return problem.robot(name.split()[0]).grasp.mu
        if kind == "vise":
            vise = name.rsplit("-", 1)[1].split()[0]
            return next(v.jaw.mu for v in problem.vises if v.name == vise)
        if kind in ("surface_round", "patch") and support is not None:
            for s in problem.surfaces:
                if s.name == support:
                    return s.mu
            for v in problem.vises:
                if v.name == support:
                    return v.jaw.mu
            return 0.5
        if kind == "robot_contact":
            head = name.split("-")[0].split()
            if len(head) == 2 and head[1] in problem.robot(head[0]).contacts:
                return problem.robot(head[0]).contacts[head[1]].mu
            tool = problem.object(head[0])
            if tool.tip is not None:
                return tool.tip.mu
    except (KeyError, StopIteration):
        pass
    return float(joint["parameters"]["mu"])


def _task_world(op: dict[str, Any]) -> np.ndarray:
    F = list_to_pose(op["task_frame"])
    return mech.transform_wrench(F[:3, :3], F[:3, 3], np.asarray(op["task_wrench"], float))


@dataclass
class _Op:
    index: int
    op: dict[str, Any]
    robot: str
    interface: str
    part: str | None
    acted_root: str


def _operator_parts(ctx: _Ctx, k: int) -> tuple[list[_Op], list[dict[str, Any]]]:
    from lgpforce.execution import _interface, _PlanContext, acting_robot

    pctx = _PlanContext.__new__(_PlanContext)
    pctx.plan, pctx.problem = ctx.plan, ctx.problem
    ops = []
    for i, op in enumerate(ctx.plan.get("forceful_operations", [])):
        if op["keyframe"] != k:
            continue
        robot = acting_robot(op)
        interface, part = _interface(pctx, op, robot)
        acted = ctx.root(k, ctx.problem.task.operations[op["operation"]].object)
        ops.append(_Op(i, op, robot, interface, part, acted))
    holding = [c for c in ctx.plan.get("holding_chains", []) if c["keyframe"] == k]
    return ops, holding


def _build(ctx: _Ctx, k: int, sample: Sample, options: SimOptions,
           programs: dict[str, Any] | None = None) -> _Built:
    """The MuJoCo scene of operator ``k`` under ``sample``; with ``programs`` (robot -> its first
    :class:`~lgpforce.execution.OperationSetpoints` at ``k``) the acting hands are impedance
    driven: six joints of the K frame with the program's stiffness and damping."""
    problem = ctx.problem
    B = _SceneBuilder(ctx, k, sample, options)
    ops, holding = _operator_parts(ctx, k)
    joints = []
    for j in [j for o in ops for j in o.op["chain"]] + holding:
        if all(j["name"] != x["name"] or j["type"] != x["type"] for x in joints):
            joints.append(j)
    acted = sorted({o.acted_root for o in ops})
    carried: list[str] = []
    tools: dict[str, str] = {}
    hands: dict[str, str] = {}
    effectors: dict[str, tuple[str, str]] = {}
    tool_load: dict[str, np.ndarray] = {}
    press: list[np.ndarray] = []
    press_body: list[str] = []
    weld_anchor: list[list[float]] = []
    notes: list[str] = []
    measurable: set[str] = set()
    line_shift: dict[str, np.ndarray] = {}
    for root in acted:
        B.add_object(root)
    # carried objects (holding chains): the held object's assembly in a fixed hand
    for j in holding:
        if j["type"] == "grasp":
            root = ctx.root(k, j["parameters"]["body"])
            B.add_object(root)
            carried.append(root)
    # objects resting on simulated objects (weights on the beam), recursively
    changed = True
    while changed:
        changed = False
        for name, e in ctx.kf(k)["objects"].items():
            a = e["attached"]
            if a["kind"] == "resting" and a["on"] in B.bodies and name not in B.bodies:
                B.add_object(name)
                changed = True
    # supports of every simulated root (carried ones are in the air)
    for root in list(B.bodies):
        if root in carried:
            continue
        a = ctx.kf(k)["objects"][root]["attached"]
        on = a.get("on") or a.get("resting_on") or (a.get("vise") if a["kind"] == "vise"
                                                    else None)
        if a["kind"] == "vise":
            on = a["vise"]
        if on is None:
            continue
        joint = next((j for j in joints if j["type"] in ("surface_round", "patch")
                      and j["name"] == f"{root}-{on}"), None)
        # the problem's friction (physical truth) with the sample's change on top
        B.support(root, on, joint)
    # vises clamping a simulated root
    for j in joints:
        if j["type"] != "vise":
            continue
        root = ctx.root(k, j["parameters"]["body"])
        vise = next(v for v in problem.vises if v.name == j["name"].rsplit("-", 1)[1].split()[0])
        F = list_to_pose(j["frame"])
        T_root = ctx.pose(k, root)
        width = _extent(problem.object(root).shape, T_root, F[:3, 1])
        r, delta = B.radius_of(j, vise.jaw.pad_radius, root)
        B.pads_on(B.spec.worldbody, f"vise/{vise.name}", F, np.eye(4), width,
                  vise.jaw.normal_force, B.part_geom(root),
                  B.mu_of(j, _true_mu(problem, j)), r, delta,
                  _Pad("", "", j["name"], "fixture", None))
    # hands that are not acting: fixed at the grasp frame with two pads
    acting = {o.robot for o in ops}
    for j in joints:
        if j["type"] != "grasp":
            continue
        robot = j["name"].split()[0]
        if robot in acting:
            continue
        part = j["parameters"]["body"]
        F = list_to_pose(j["frame"])
        hand = f"hand/{robot}"
        body = B.spec.worldbody.add_body(name=hand, pos=F[:3, 3].tolist(),
                                         quat=_mjquat(F[:3, :3]))
        hands[hand] = robot
        width = _extent(problem.object(part).shape, ctx.pose(k, part), F[:3, 1])
        r, delta = B.radius_of(j, problem.robot(robot).grasp.pad_radius, part)
        role = "carry" if ctx.root(k, part) in carried else "fixture"
        B.pads_on(body, hand, F, F, width, problem.robot(robot).grasp.normal_force,
                  B.part_geom(part), B.mu_of(j, _true_mu(problem, j)), r, delta,
                  _Pad("", "", j["name"], role, robot))
    # the acting hands
    for robot in sorted(acting):
        mine = [o for o in ops if o.robot == robot]
        o0 = mine[0]
        T_tcp = list_to_pose(next(j for j in o0.op["chain"] if j["type"] == "robot_joints"
                                  and j["parameters"]["robot"] == robot)["frame"])
        name = f"effector/{robot}"
        E = B.spec.worldbody.add_body(name=name, pos=T_tcp[:3, 3].tolist(),
                                      quat=_mjquat(T_tcp[:3, :3]), gravcomp=1.0)
        # the verdict is static, so the hand's inertia only shapes the transient; giving it the
        # acted body's scale keeps MuJoCo's iterative friction solver converged (a 20x heavier
        # hand lets the chain creep by ~0.1 rad/s under a torque the friction holds)
        acted_body = B.bodies[o0.acted_root]
        mass, inertia = float(acted_body.mass), float(min(acted_body.inertia))
        prog = (programs or {}).get(robot)
        if prog is None and options.hold_joints:
            # the arm's residual stiffness as six weak joint springs with (implicit) dampers
            kt, kr = options.hold_stiffness
            dt_, dr_ = options.hold_damping
            for i in range(6):
                E.add_joint(name=f"{name}/hold{i}", type=mujoco.mjtJoint.mjJNT_SLIDE if i < 3
                            else mujoco.mjtJoint.mjJNT_HINGE, axis=np.eye(3)[i % 3].tolist(),
                            stiffness=kt if i < 3 else kr, damping=dt_ if i < 3 else dr_)
        elif prog is None:
            E.add_freejoint(name=f"free/{name}")
        else:
            # the Cartesian impedance of the exported program: slides along and hinges about
            # the K frame's axes through its origin, joint springs K and dampers D (implicit)
            EK = prog.ee_T_K
            for i in range(6):
                E.add_joint(name=f"{name}/imp{i}", type=mujoco.mjtJoint.mjJNT_SLIDE if i < 3
                            else mujoco.mjtJoint.mjJNT_HINGE, axis=EK[:3, i % 3].tolist(),
                            pos=EK[:3, 3].tolist(), stiffness=float(prog.stiffness[i]),
                            damping=float(prog.damping[i]), springref=0.0)
            # explicit springs stay stable for omega * dt <= 0.5
            lim = (options.timestep / 0.5) ** 2
            mass = max(mass, float(max(prog.stiffness[:3])) * lim)
            inertia = max(inertia, float(max(prog.stiffness[3:])) * lim)
        E.explicitinertial = True
        E.mass = mass
        E.inertia = [inertia] * 3
        E.add_site(name=f"{name}/tcp")
        touches = o0.acted_root
        grasp_j = next((j for j in o0.op["chain"] if j["type"] == "grasp"
                        and j["name"].startswith(f"{robot} ")), None)
        contact_j = next((j for j in o0.op["chain"] if j["type"] == "robot_contact"), None)
        if o0.interface in ("grasp", "tool") and grasp_j is not None:
            part = grasp_j["parameters"]["body"]
            if o0.interface == "tool":
                B.add_object(part)
                tools[part] = robot
                T_tool = ctx.pose(k, part)
                obj = problem.object(part)
                com = T_tool[:3, :3] @ obj.centre_of_mass() + T_tool[:3, 3]
                f = np.array([0.0, 0.0, obj.mass * problem.gravity])
                tool_load[robot] = np.concatenate([f, cross3(com, f)])
            F = list_to_pose(grasp_j["frame"])
            width = _extent(problem.object(part).shape, ctx.pose(k, part), F[:3, 1])
            r, delta = B.radius_of(grasp_j, problem.robot(robot).grasp.pad_radius, part)
            if options.acting_grasp == "weld":
                # the fixturing question alone: the acting hand's grasp is rigid
                target = f"obj/{part}" if o0.interface == "tool" else f"obj/{o0.acted_root}"
                B.welds.append((name, target))
                weld_anchor.append((inverse(ctx.pose(k, ctx.root(k, part))) @ np.append(
                    F[:3, 3], 1.0))[:3].tolist())
                notes.append(f"{robot}'s grasp on {part} is rigid (acting_grasp='weld')")
            else:
                B.pads_on(E, name, F, T_tcp, width, problem.robot(robot).grasp.normal_force,
                          B.part_geom(part), B.mu_of(grasp_j, _true_mu(problem, grasp_j)), r,
                          delta, _Pad("", "", grasp_j["name"], "tool_grasp"
                                      if o0.interface == "tool" else "effector", robot))
            touches = part
        if contact_j is not None:
            body_name = contact_j["parameters"].get("body")
            holder = E if o0.interface != "tool" else B.bodies[o0.part]
            T_holder = T_tcp if o0.interface != "tool" else ctx.pose(k, o0.part)
            F = list_to_pose(contact_j["frame"])
            r, delta = B.radius_of(contact_j, contact_j["parameters"]["r"], body_name)
            rho = options.pad_radius
            shift = F[:3, 0] * delta[0] + F[:3, 2] * delta[1]
            p = F[:3, 3] + shift - rho * F[:3, 1]
            local = inverse(T_holder) @ np.append(p, 1.0)
            # the robot pushes where its pad touches: an offset contact moves the force line
            # with it (and a hand pushing through one pad has its centre of mass there, so the
            # applied wrench has no lever on the pad)
            line_shift[robot] = shift
            if o0.interface == "contact":
                E.ipos = (inverse(T_tcp) @ np.append(F[:3, 3] + shift, 1.0))[:3].tolist()
            gname = f"{name}/contact"
            holder.add_geom(name=gname, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[rho, 0, 0],
                            pos=local[:3].tolist(), mass=0.0, contype=0, conaffinity=0,
                            rgba=[0.9, 0.6, 0.1, 1.0])
            B.geom_body[gname] = name if o0.interface != "tool" else o0.part
            B.pair(gname, B.part_geom(body_name), B.mu_of(contact_j, _true_mu(problem, contact_j)),
                   r, _Pad(gname, B.part_geom(body_name), contact_j["name"],
                           "tip" if o0.interface == "tool" else "effector", robot))
            if o0.interface != "tool":
                touches = body_name
        elif o0.interface == "tool":
            # a spanner on a nut, a knife in a vegetable: the wrench passes by shape
            B.welds.append((f"obj/{o0.part}", f"obj/{o0.acted_root}"))
            task = list_to_pose(o0.op["task_frame"])[:3, 3]
            weld_anchor.append((inverse(ctx.pose(k, o0.acted_root)) @ np.append(task, 1))[:3]
                               .tolist())
        effectors[robot] = (name, touches)
        if o0.interface == "contact" or (o0.interface == "grasp"
                                         and options.acting_grasp == "pads") or (
                o0.interface == "tool" and contact_j is not None):
            measurable.add(robot)
    for (b1, b2), anchor in zip(B.welds, weld_anchor, strict=True):
        eq = B.spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1=b1, name2=b2)
        eq.objtype = mujoco.mjtObj.mjOBJ_BODY
        # data: anchor in body2 (3), relative pose (7; a zero quaternion takes it from the
        # initial configuration: the keyframe), torque scale (1)
        eq.data = [*anchor, 0, 0, 0, 0, 0, 0, 0, 1.0, 0.0]
        eq.solref = [2 * options.timestep, 1.0]
        eq.solimp = [0.9999, 0.9999, 0.001, 0.5, 2.0]  # stiff: a shape joint, not a spring
    # robots pressing the acted objects down (the planner's model: the normal force only)
    for j in joints:
        for term in j.get("load_terms", []):
            if term.get("kind") == "press":
                point = np.asarray(term["point"], float)
                f = np.array([0.0, 0.0, -float(term["force"])])
                w = np.concatenate([f, cross3(point, f)])
                if not any(np.allclose(w, x) for x in press):
                    press.append(w)
                    press_body.append(ctx.root(k, j["parameters"].get("body") or acted[0]))
    return _Built(B.spec, list(B.bodies), acted, carried, tools, hands, effectors, B.pads,
                  B.welds, B.geom_body, tool_load, press, press_body, B.notes + notes,
                  measurable, line_shift)


# --- running one operator -------------------------------------------------------------------


@dataclass
class OperatorResult:
    """The simulated outcome of one operator under one parameter set."""

    keyframe: int
    action: str
    held: bool
    failures: list[str]
    motion: dict[str, tuple[float, float]]  # body -> (max m, max rad) over the hold windows
    slips: dict[str, tuple[float, float]]  # "hand on part" -> (max m, max rad)
    torque_ratio: dict[str, float]  # robot -> max |tau_i| / limit_i
    delivered: list[dict[str, Any]]  # per operation: commanded and delivered wrench
    outcome: str
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"keyframe": self.keyframe, "action": self.action, "held": self.held,
                "failures": self.failures,
                "motion": {k: {"m": v[0], "rad": v[1]} for k, v in self.motion.items()},
                "slips": {k: {"m": v[0], "rad": v[1]} for k, v in self.slips.items()},
                "torque_ratio": self.torque_ratio, "delivered": self.delivered,
                "outcome": self.outcome, "notes": self.notes}


def _ramp(t: float, t0: float, dur: float) -> float:
    return min(1.0, max(0.0, (t - t0) / dur)) if dur > 0 else float(t >= t0)


def _apply_at_com(d: mujoco.MjData, m: mujoco.MjModel, bid: int, W: np.ndarray) -> None:
    """Add a world wrench (about the world origin) to a body's ``xfrc_applied`` (at its CoM)."""
    c = d.xipos[bid]
    d.xfrc_applied[bid, :3] += W[:3]
    d.xfrc_applied[bid, 3:] += W[3:] - cross3(c, W[:3])


def _pair_wrench(m: mujoco.MjModel, d: mujoco.MjData, on_geoms: set[int],
                 from_geoms: set[int]) -> np.ndarray:
    """World wrench (about the origin) that contacts between ``from_geoms`` and ``on_geoms``
    exert on the ``on_geoms`` side."""
    W = np.zeros(6)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        g1, g2 = c.geom1, c.geom2
        if g1 in on_geoms and g2 in from_geoms:
            sign = -1.0  # the contact force acts on geom2 (+) and on geom1 (-)
        elif g2 in on_geoms and g1 in from_geoms:
            sign = 1.0
        else:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        R = c.frame.reshape(3, 3)  # rows: normal, tangent1, tangent2
        f = R.T @ f6[:3]
        t = R.T @ f6[3:]
        W += sign * np.concatenate([f, t + cross3(c.pos, f)])
    return W


def simulate_operator(plan: dict[str, Any], problem: Problem, keyframe: int,
                      sample: Sample | None = None, options: SimOptions | None = None,
                      execution_model: Any = None) -> OperatorResult:
    """Simulate the chains of one operator (keyframe) under one parameter set."""
    with _mujoco_warnings() as messages:
        result = _simulate_operator(plan, problem, keyframe, sample, options, execution_model)
    result.notes += [f"MuJoCo: {m.strip()}" for m in messages]
    return result


@contextlib.contextmanager
def _mujoco_warnings() -> Any:
    """Collect MuJoCo's warnings instead of letting it append them to MUJOCO_LOG.TXT in the
    working directory (instabilities are detected and reported by the caller)."""
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        yield messages
    finally:
        mujoco.set_mju_user_warning(previous)


def _simulate_operator(plan: dict[str, Any], problem: Problem, keyframe: int,
                       sample: Sample | None, options: SimOptions | None,
                       execution_model: Any) -> OperatorResult:
    options = options or SimOptions()
    sample = sample or Sample()
    ctx = _Ctx(plan, problem)
    ops, holding = _operator_parts(ctx, keyframe)
    programs: dict[int, Any] = {}
    first_program: dict[str, Any] = {}
    if options.drive == "impedance" and ops:
        from lgpforce.execution import ExecutionModel, setpoints

        progs = setpoints(plan, problem, execution_model or ExecutionModel())
        programs = {p.index: p for p in progs if p.keyframe == keyframe}
        for o in ops:
            first_program.setdefault(o.robot, programs[o.index])
    built = _build(ctx, keyframe, sample, options, first_program)
    m = built.spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    action = ctx.kf(keyframe)["action"]
    bid = {name: m.body(f"obj/{name}").id for name in built.roots}
    eff = {r: m.body(v[0]).id for r, v in built.effectors.items()}
    hand_ids = {h: m.body(h).id for h in built.hands}

    def geoms_of(body_ids: set[int]) -> set[int]:
        out = set()
        for g in range(m.ngeom):
            b = int(m.geom_bodyid[g])
            while b != 0 and b not in body_ids:
                b = int(m.body_parentid[b])
            if b in body_ids:
                out.add(g)
        return out

    # the commanded world wrench of each operation and its phase times
    t = options.settle
    windows = []
    commands: dict[int, np.ndarray] = {}
    for o in ops:
        task = _task_world(o.op)
        ex = np.asarray(o.op["exerted_wrench_world"], float)
        s = sample.scale.get(o.index, 1.0)
        W = (ex - task) + s * task
        shift = built.line_shift.get(o.robot)
        if shift is not None:
            W = np.concatenate([W[:3], W[3:] + cross3(shift, W[:3])])
        commands[o.index] = W
        windows.append((o, t, t + options.ramp, t + options.ramp + options.hold))
        t += options.ramp + options.hold
    if not ops:
        windows.append((None, t, t, t + options.hold))
        t += options.hold
    total = t
    spring_adr = {r: [int(m.jnt_qposadr[m.joint(f"{built.effectors[r][0]}/imp{i}").id])
                      for i in range(6)] for r in first_program}
    spring_dof = {r: [int(m.jnt_dofadr[m.joint(f"{built.effectors[r][0]}/imp{i}").id])
                      for i in range(6)] for r in first_program}

    def command(robot: str, now: float) -> np.ndarray:
        W = np.zeros(6)
        prev = np.zeros(6)
        for o, t0, t1, _t2 in windows:
            if o is None or o.robot != robot:
                continue
            a = _ramp(now, t0, t1 - t0)
            if now >= t0:
                W = prev + a * (commands[o.index] - prev)
            prev = commands[o.index]
        return W

    def impedance(robot: str, now: float) -> np.ndarray:
        """Move the program's target (the joint springs' rest positions: the K-frame offset,
        ramped linearly from the previous target) and return the world wrench the springs and
        dampers apply to the hand (what the robot exerts)."""
        offset = np.zeros(6)
        for o, t0, t1, _t2 in windows:
            if o is None or o.robot != robot or now < t0:
                continue
            a = _ramp(now, t0, t1 - t0)
            offset = offset + a * (programs[o.index].offset - offset)
        m.qpos_spring[spring_adr[robot]] = offset
        prog = first_program[robot]
        T_K = _body_pose(d, eff[robot]) @ prog.ee_T_K
        F_K = d.qfrc_passive[spring_dof[robot]]
        f = T_K[:3, :3] @ F_K[:3]
        return np.concatenate([f, T_K[:3, :3] @ F_K[3:] + cross3(T_K[:3, 3], f)])

    steps = int(round(total / options.timestep))
    settle_pose: dict[str, np.ndarray] = {}
    rel0: dict[str, np.ndarray] = {}
    motion = {name: (0.0, 0.0) for name in built.acted + built.carried}
    slips: dict[str, tuple[float, float]] = {}
    torque_ratio: dict[str, float] = {}
    delivered_acc: dict[int, list[np.ndarray]] = {o.index: [] for o in ops}
    hand_acc: dict[str, list[np.ndarray]] = {h: [] for h in built.hands}
    applied_acc: dict[str, list[np.ndarray]] = {r: [] for r in built.effectors}
    # geoms for wrench measurements
    root_geoms = {name: geoms_of({bid[name]}) for name in built.roots}
    eff_geoms = {r: geoms_of({eff[r]}) for r in eff}
    tool_geoms = {r: set().union(*[root_geoms[tl] for tl, rr in built.tools.items() if rr == r])
                  for r in eff}
    hand_geoms = {h: geoms_of({hid}) for h, hid in hand_ids.items()}
    unstable = False

    E0 = {r: _body_pose(d, e_id) for r, e_id in eff.items()}
    for r, e_id in eff.items():
        E0[r][:3, 3] = d.xipos[e_id]

    def hold(robot: str) -> np.ndarray:
        """The arm's residual stiffness: a weak spring-damper of the hand's centre of mass to
        where it started (``hold_stiffness``, ``hold_damping``); it keeps the otherwise free
        hand from drifting and adds at most ~2 % of a twist at the slip tolerance."""
        e_id = eff[robot]
        kt, kr = options.hold_stiffness
        dt_, dr_ = options.hold_damping
        c = d.xipos[e_id]
        R = d.xmat[e_id].reshape(3, 3)
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, e_id, vel, 0)
        w_E = vel[:3]
        v_c = vel[3:] + cross3(w_E, c - d.xpos[e_id])
        f = kt * (E0[robot][:3, 3] - c) - dt_ * v_c
        E = E0[robot][:3, :3] @ R.T  # small-angle rotation error (the spring is weak anyway)
        tau = kr * 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) \
            - dr_ * w_E
        return np.concatenate([f, tau + cross3(c, f)])

    def relative_pairs() -> dict[str, np.ndarray]:
        out = {}
        for r, (_e_name, touches) in built.effectors.items():
            T_E = _body_pose(d, eff[r])
            holder = ctx.root(keyframe, touches)
            if holder in bid:
                out[f"{r} hand on {touches}"] = inverse(_body_pose(d, bid[holder])) @ T_E
        for tl, r in built.tools.items():
            out[f"{tl} in {r}'s hand"] = inverse(_body_pose(d, eff[r])) @ _body_pose(d, bid[tl])
        return out

    for step in range(steps):
        now = d.time
        d.xfrc_applied[:] = 0.0
        for r, e_id in eff.items():
            if r in first_program:
                W = impedance(r, now)  # applied by the joint springs, not through xfrc
                _apply_at_com(d, m, e_id, built.tool_load.get(r, np.zeros(6)))
            else:
                W = command(r, now) + (0.0 if options.hold_joints else hold(r))
                _apply_at_com(d, m, e_id, W + built.tool_load.get(r, np.zeros(6)))
            applied_acc.setdefault(r, [])
            W_total = W + built.tool_load.get(r, np.zeros(6))
            if step % options.check_every == 0 and any(t1 <= now < t2
                                                      for _o, _t0, t1, t2 in windows):
                applied_acc[r].append(W_total)
        for W, body in zip(built.press, built.press_body, strict=True):
            _apply_at_com(d, m, bid[body], W)
        mujoco.mj_step(m, d)
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number or not np.all(
                np.isfinite(d.qpos)):
            unstable = True  # MuJoCo resets the state after a bad acceleration
            break
        now = d.time
        if abs(now - options.settle) < options.timestep / 2 or (not settle_pose and
                                                               now >= options.settle):
            settle_pose = {n: _body_pose(d, bid[n]) for n in built.roots}
            rel0 = relative_pairs()
        in_hold = [(o, t2) for o, _t0, t1, t2 in windows if t1 <= now <= t2]
        if settle_pose and in_hold and (step % options.check_every == 0 or step == steps - 1):
            for n in motion:
                dp, da = _pose_delta(settle_pose[n], _body_pose(d, bid[n]))
                motion[n] = (max(motion[n][0], dp), max(motion[n][1], da))
            for key, T in relative_pairs().items():
                if key in rel0:
                    dp, da = _pose_delta(rel0[key], T)
                    old = slips.get(key, (0.0, 0.0))
                    slips[key] = (max(old[0], dp), max(old[1], da))
            late = [o for o, t2 in in_hold if now >= t2 - 0.3 * options.hold]
            for o in late:
                if o is None:
                    continue
                src = eff_geoms[o.robot] if o.interface != "tool" else tool_geoms[o.robot]
                delivered_acc[o.index].append(_pair_wrench(m, d, root_geoms[o.acted_root], src))
            if late:
                for h in built.hands:
                    on = set().union(*root_geoms.values())
                    hand_acc[h].append(_pair_wrench(m, d, on, hand_geoms[h]))
    failures: list[str] = []
    notes = list(built.notes)
    if unstable:
        failures.append("simulation diverged")
    tol_p, tol_a = options.position_tol, options.angle_tol
    for n, (dp, da) in motion.items():
        if dp > tol_p or da > tol_a:
            what = "slipped in its grasp" if n in built.carried else "moved"
            failures.append(f"{n} {what}: {dp * 1000:.1f} mm, {math.degrees(da):.2f} deg")
    for key, (dp, da) in slips.items():
        if dp > tol_p or da > tol_a:
            failures.append(f"{key} slipped: {dp * 1000:.1f} mm, {math.degrees(da):.2f} deg")
    # joint torques: acting robots with what they apply, holding robots with what they exert
    for r, acc in applied_acc.items():
        if not acc:
            continue
        W = acc[-1] if options.drive == "impedance" else max(acc, key=lambda w: np.abs(w).sum())
        torque_ratio[r] = _torque_ratio(ctx, r, keyframe, W)
    for h, acc in hand_acc.items():
        if acc:
            r = built.hands[h]
            torque_ratio[r] = max(torque_ratio.get(r, 0.0),
                                  _torque_ratio(ctx, r, keyframe, np.mean(acc, axis=0)))
    for r, v in torque_ratio.items():
        if v > 1.0 + 1e-6:
            failures.append(f"{r} joint torques over their limits: {v:.2f}")
    delivered = []
    outcome_bits = []
    for o in ops:
        cmd = commands[o.index]
        acc = delivered_acc[o.index]
        measured = np.mean(acc, axis=0) if acc else None
        F = list_to_pose(o.op["task_frame"])
        cmd_local = mech.inverse_transform_wrench(F[:3, :3], F[:3, 3], cmd)
        entry = {"operation": o.op["operation"], "commanded_local": cmd_local.tolist()}
        if measured is not None and o.robot in built.measurable:
            got = mech.inverse_transform_wrench(F[:3, :3], F[:3, 3], measured)
            entry["delivered_local"] = got.tolist()
            err = float(np.linalg.norm(got - cmd_local) / max(np.linalg.norm(cmd_local), 1e-9))
            entry["relative_error"] = err
            if options.drive == "impedance":
                target = np.asarray(o.op["exerted_wrench_local"], float)
                err = float(np.linalg.norm(got - target) / max(np.linalg.norm(target), 1e-9))
                entry["relative_error_to_plan"] = err
            ok = err <= options.wrench_tol
        else:
            entry["delivered_local"] = None
            entry["note"] = "through a weld (shape joint): delivered by construction"
            ok = True
        delivered.append(entry)
        w = cmd_local
        outcome_bits.append(f"{o.op['operation']}: f=({w[0]:.1f}, {w[1]:.1f}, {w[2]:.1f}) N, "
                            f"t=({w[3]:.2f}, {w[4]:.2f}, {w[5]:.2f}) N*m "
                            + ("delivered" if ok else "NOT delivered"))
        if not ok:
            off = entry.get("relative_error_to_plan", entry.get("relative_error", 0.0))
            failures.append(f"{o.op['operation']}: delivered wrench off by {off:.0%}")
    held = not failures
    if ops:
        outcome = ("task wrench reached the acted object while it stayed fixtured: "
                   if held else "chain failed: ") + "; ".join(outcome_bits)
    else:
        outcome = "carried object stayed in the grasp" if held else "carry failed"
    return OperatorResult(keyframe, action, held, failures, motion, slips, torque_ratio,
                          delivered, outcome, notes)


def _torque_ratio(ctx: _Ctx, robot: str, k: int, W: np.ndarray) -> float:
    entry = ctx.robot_entry(robot)
    tau = arm_statics(entry["finger_opening"], ctx.q(k, robot), list_to_pose(entry["base"]), W)
    return float(np.max(np.abs(tau) / np.asarray(entry["torque_limits"], float)))


# --- the whole plan -------------------------------------------------------------------------


@dataclass
class OperatorSummary:
    keyframe: int
    action: str
    nominal: OperatorResult
    predicted: float | None
    samples: int = 0
    successes: int = 0
    failure_counts: dict[str, int] = field(default_factory=dict)

    @property
    def rate(self) -> float | None:
        return self.successes / self.samples if self.samples else None

    def to_dict(self) -> dict[str, Any]:
        lo, hi = wilson_interval(self.successes, self.samples) if self.samples else (None, None)
        return {"keyframe": self.keyframe, "action": self.action,
                "predicted_probability": self.predicted, "nominal": self.nominal.to_dict(),
                "samples": self.samples, "successes": self.successes,
                "simulated_rate": self.rate, "interval": [lo, hi],
                "failure_counts": self.failure_counts}


@dataclass
class SimulationReport:
    plan: str
    operators: list[OperatorSummary]
    seed: int
    options: SimOptions

    @property
    def nominal_held(self) -> bool:
        return all(o.nominal.held for o in self.operators)

    @property
    def predicted(self) -> float | None:
        ps = [o.predicted for o in self.operators]
        return float(np.prod(ps)) if ps and all(p is not None for p in ps) else None

    @property
    def rate(self) -> float | None:
        rs = [o.rate for o in self.operators]
        return float(np.prod(rs)) if rs and all(r is not None for r in rs) else None

    def to_dict(self) -> dict[str, Any]:
        return {"plan": self.plan, "seed": self.seed, "nominal_held": self.nominal_held,
                "predicted_success_probability": self.predicted, "simulated_rate": self.rate,
                "options": {k: getattr(self.options, k) for k in self.options.__dataclass_fields__},
                "operators": [o.to_dict() for o in self.operators]}

    def summary(self) -> str:
        lines = [f"{self.plan}: nominal run {'holds' if self.nominal_held else 'FAILS'}"]
        if self.rate is not None:
            p = "-" if self.predicted is None else f"{self.predicted:.3f}"
            lines[0] += f"; simulated success {self.rate:.3f} vs predicted P {p}"
        for o in self.operators:
            pred = "-" if o.predicted is None else f"{o.predicted:.3f}"
            rate = "" if o.rate is None else (f", simulated {o.successes}/{o.samples} = "
                                              f"{o.rate:.3f}")
            lines.append(f"  keyframe {o.keyframe} {o.action}: nominal "
                         f"{'holds' if o.nominal.held else 'fails'}, predicted P {pred}{rate}")
            for f in o.nominal.failures[:3]:
                lines.append(f"      nominal: {f}")
            if o.failure_counts:
                top = sorted(o.failure_counts.items(), key=lambda kv: -kv[1])[:3]
                lines.append("      sample failures: " + "; ".join(f"{k} x{v}" for k, v in top))
        return "\n".join(lines)


def _operator_keyframes(plan: dict[str, Any]) -> list[int]:
    ks = {op["keyframe"] for op in plan.get("forceful_operations", [])}
    ks |= {c["keyframe"] for c in plan.get("holding_chains", [])}
    return sorted(ks)


def _predicted(plan: dict[str, Any], problem: Problem) -> dict[int, float]:
    rob = plan.get("robustness") or {}
    ops = rob.get("operators")
    if not ops:
        from lgpforce.robust import certify

        return {o.keyframe: o.probability for o in certify(plan, problem).operators}
    return {int(o["keyframe"]): float(o["probability"]) for o in ops}


def _failure_key(text: str) -> str:
    """The kind of a failure without its numbers (``"bottle moved"``)."""
    return text.split(":")[0].strip() if ":" in text else re.sub(r"[\d.]+", "", text).strip()


def simulate(plan: dict[str, Any], problem: Problem, perturb: int = 0, seed: int = 0,
             options: SimOptions | None = None, model: Perturbation | None = None,
             keyframes: list[int] | None = None) -> SimulationReport:
    """Simulate every operator of a solved plan: the nominal run and ``perturb`` samples of the
    robustness model (seeded), beside the certificate's predicted ``P`` per operator."""
    if plan.get("status") != "solved":
        raise ValueError(f"the plan is {plan.get('status')!r}; only solved plans are simulated")
    options = options or SimOptions()
    model = model or Perturbation.of(problem)
    predicted = _predicted(plan, problem)
    ctx = _Ctx(plan, problem)
    summaries = []
    for k in keyframes if keyframes is not None else _operator_keyframes(plan):
        nominal = simulate_operator(plan, problem, k, Sample(), options)
        s = OperatorSummary(k, ctx.kf(k)["action"], nominal, predicted.get(k))
        if perturb > 0:
            ops, holding = _operator_parts(ctx, k)
            joints = [j for o in ops for j in o.op["chain"]] + holding
            rng = np.random.default_rng([seed, k, 7])
            for smp in draw_samples(joints, [o.index for o in ops], model, perturb, rng):
                r = simulate_operator(plan, problem, k, smp, replace(options, drive="wrench"))
                s.samples += 1
                s.successes += int(r.held)
                for f in r.failures:
                    key = _failure_key(f)
                    s.failure_counts[key] = s.failure_counts.get(key, 0) + 1
        summaries.append(s)
    return SimulationReport(plan.get("skeleton_text", ""), summaries, seed, options)


# --- joint trajectory playback -----------------------------------------------------------------


def track_trajectory(plan: dict[str, Any], problem: Problem, export_doc: dict[str, Any] | None
                     = None, kp: tuple[float, ...] = (600, 600, 600, 600, 250, 150, 50),
                     kd: tuple[float, ...] = (50, 50, 50, 20, 20, 20, 10),
                     armature: float = 0.1, timestep: float = 0.001
                     ) -> dict[str, dict[str, float]]:
    """Play the exported joint trajectories on MuJoCo's Panda (arms alone: no objects, no
    carried loads) with joint impedance control ``tau = kp (q_d - q) + kd (qd_d - qd) +
    bias(q, qd)`` (Franka-like gains; ``armature`` stands for the motors' reflected inertia,
    which the URDF leaves out); report per robot the largest tracking error (rad) and the
    largest ``|tau_i| / limit_i``."""
    from lgpforce.execution import export

    doc = export_doc or export(plan, problem, "json")
    out = {}
    Kp, Kd = np.asarray(kp, float), np.asarray(kd, float)
    for r in plan["robots"]:
        m = _panda_model(float(r["finger_opening"]))
        m.opt.timestep = timestep
        m.dof_armature[:] = armature
        d = mujoco.MjData(m)
        pts = doc["joint_trajectories"][r["name"]]["points"]
        ts = np.array([p["time_from_start"] for p in pts])
        Q = np.array([p["positions"] for p in pts])
        V = np.array([p["velocities"] for p in pts])
        grid = np.arange(0.0, ts[-1], timestep)
        Qd = np.stack([np.interp(grid, ts, Q[:, j]) for j in range(7)], axis=1)
        Vd = np.stack([np.interp(grid, ts, V[:, j]) for j in range(7)], axis=1)
        d.qpos[:] = Q[0]
        limits = np.asarray(r["torque_limits"], float)
        worst_err, worst_tau = 0.0, 0.0
        with _mujoco_warnings() as messages:
            for i in range(len(grid)):
                mujoco.mj_forward(m, d)
                tau = Kp * (Qd[i] - d.qpos) + Kd * (Vd[i] - d.qvel) + d.qfrc_bias
                d.qfrc_applied[:] = tau
                mujoco.mj_step(m, d)
                worst_err = max(worst_err, float(np.max(np.abs(Qd[i] - d.qpos))))
                worst_tau = max(worst_tau, float(np.max(np.abs(tau) / limits)))
                if messages:  # unstable: MuJoCo reset the state
                    worst_err = worst_tau = math.inf
                    break
        out[r["name"]] = {"max_tracking_error_rad": worst_err, "max_torque_ratio": worst_tau,
                          "duration_s": float(ts[-1])}
        # the model is cached: leave it as it was
        m.dof_armature[:] = 0.0
    return out


# --- the scene as MJCF ------------------------------------------------------------------------


def scene_xml(plan: dict[str, Any], problem: Problem, keyframe: int, arms: bool = True,
              options: SimOptions | None = None) -> str:
    """The reduced scene of one operator as MJCF, optionally with the Panda arms (collision
    meshes of the example-robot-data URDF, posed at the keyframe, gravity compensated, not in
    any contact pair) for viewing: ``python -m mujoco.viewer --mjcf FILE``."""
    ctx = _Ctx(plan, problem)
    built = _build(ctx, keyframe, Sample(), options or SimOptions())
    spec = built.spec
    qpos_arms = []
    if arms:
        for r in plan["robots"]:
            child = _panda_spec(float(r["finger_opening"]))
            for b in child.bodies:
                b.gravcomp = 1.0
            for g in child.geoms:
                g.contype, g.conaffinity = 0, 0
            T = list_to_pose(r["base"])
            frame = spec.worldbody.add_frame(pos=T[:3, 3].tolist(), quat=_mjquat(T[:3, :3]))
            spec.attach(child, prefix=f"{r['name']}/", frame=frame)
            qpos_arms.append((r["name"], ctx.q(keyframe, r["name"])))
    m = spec.compile()
    qpos = m.qpos0.copy()
    for name, q in qpos_arms:
        for i in range(7):
            jid = m.joint(f"{name}/panda_joint{i + 1}").id
            qpos[m.jnt_qposadr[jid]] = q[i]
    key = spec.add_key()
    key.name = f"keyframe{keyframe}"
    key.qpos = qpos.tolist()
    return spec.to_xml()


# --- the paper's experiments: predicted vs simulated -------------------------------------------

#: (group, label, problem file, skeleton, cost threshold) of the reference paper's robustness
#: experiments (docs/robustness.md): bottle surfaces, nut weights, knife top grasps.
PAPER_CASES: tuple[tuple[str, str, str, str, float], ...] = tuple(
    # the blue-mat skeleton solves at threshold 0.3 (the nominal program stops at the palm's
    # contact constraint for seeds 0-3), as in the search of docs/robustness.md
    [("bottle surfaces", label, "bottle_robust_surfaces.yaml", sk, c) for label, sk, c in (
        ("table", "contact_twist left palm cap bottle; remove_cap left cap bottle top", math.inf),
        ("blue mat, threshold 0.3", "pick left bottle side; place left bottle blue_mat; "
         "contact_twist left palm cap bottle; remove_cap left cap bottle top", 0.3),
        ("red mat", "pick left bottle side; place left bottle red_mat; contact_twist left palm "
                    "cap bottle; remove_cap left cap bottle top", math.inf))]
    + [("nut weights", f"{w.split('_')[1]} ({m} kg)", "nut_three_weights.yaml",
        f"pick left {w} side; place left {w} beam; pick left spanner top; "
        "tool_twist left spanner nut bolt", math.inf)
       for w, m in (("weight_light", 2.6), ("weight_medium", 3.5), ("weight_heavy", 4.4))]
    # knife: the robust soft-food plan is the one the margin ladder finds below cost 1.2 (at
    # 1.0 and below no top grasp certifies); the hard-food top grasp is infeasible nominally
    + [("knife top grasps", f"{food}, threshold {'inf' if math.isinf(c) else c}",
        f"cutting_knife_top_{food.split()[0]}.yaml",
        "close_vise vise cucumber; pick left knife top; slice_cut left knife cucumber", c)
       for food, c in (("soft (3 N)", math.inf), ("soft (3 N)", 1.2), ("hard (5 N)", math.inf))])


@dataclass
class PaperRow:
    group: str
    label: str
    skeleton: str
    solved: bool
    predicted: float | None = None
    simulated: float | None = None
    interval: tuple[float, float] | None = None
    rigid: float | None = None  # with the acting hand's grasp rigid: the fixturing alone
    predicted_rigid: float | None = None  # the certificate's model without those grasps
    nominal: str = ""
    failures: str = ""
    note: str = ""


def paper_experiments(root: str | Path = ".", samples: int = 100, seed: int = 0,
                      say: Any = print) -> list[PaperRow]:
    """Solve each case of :data:`PAPER_CASES` (seed 0) and simulate every operator of its plan
    with ``samples`` perturbed parameter sets; the plan's simulated rate is the product of its
    operators' rates (operators are independent in the robustness model too)."""
    from lgpforce.nlp import SolveOptions
    from lgpforce.problem import load_problem
    from lgpforce.search import solve_within

    rows = []
    for group, label, file, skeleton, threshold in PAPER_CASES:
        problem = load_problem(Path(root) / "problems" / file)
        plan = None
        path_note = ""
        for solve_seed in range(4):  # a few restarts, as the search would
            result = solve_within(problem, skeleton, SolveOptions(seed=solve_seed), threshold)
            if result.solved:
                plan = result.plan
                break
            reasons = list(result.reasons)
            if plan is None and reasons and all(str(x).startswith("path:") for x in reasons) \
                    and result.plan.get("keyframes"):
                # the keyframes and chains are certified; only the collision-free path between
                # them failed: the chains can still be simulated
                plan = dict(result.plan, status="solved")
                path_note = "path stage failed: " + str(reasons[0]).removeprefix("path: ")
        if plan is None:
            rows.append(PaperRow(group, label, skeleton, False, note="no plan (4 seeds)"))
            say(f"{group} / {label}: no plan")
            continue
        report = simulate(plan, problem, samples, seed)
        row = PaperRow(group, label, skeleton, True, plan.get("success_probability"),
                       report.rate, note=path_note)
        n = samples
        k = round((report.rate or 0.0) * n)
        row.interval = wilson_interval(k, n) if len(report.operators) == 1 else None
        row.nominal = "holds" if report.nominal_held else "fails"
        counts: dict[str, int] = {}
        for o in report.operators:
            for key, v in o.failure_counts.items():
                counts[key] = counts.get(key, 0) + v
        row.failures = "; ".join(f"{key} ({v})" for key, v in
                                 sorted(counts.items(), key=lambda kv: -kv[1])[:2])
        if any(o.interface in ("tool", "grasp") for k in _operator_keyframes(plan)
               for o in _operator_parts(_Ctx(plan, problem), k)[0]):
            rigid = simulate(plan, problem, samples, seed, SimOptions(acting_grasp="weld"))
            row.rigid = rigid.rate
            row.predicted_rigid = _predicted_without_acting_grasps(plan, problem)
        if group == "knife top grasps":
            att = plan["keyframes"][-1]["objects"]["knife"]["attached"]
            tcp_in_knife = inverse(list_to_pose(att["relative_pose"]))[:3, 3]
            handle = problem.object("knife").handle
            row.note = "; ".join(x for x in (
                f"grasp {(tcp_in_knife[0] - handle.start) * 100:.1f} cm from the butt",
                path_note) if x)
        say(f"{group} / {label}: predicted {row.predicted:.3f}, simulated {row.simulated:.3f}"
            + (f", rigid grasp {row.rigid:.3f}" if row.rigid is not None else ""))
        rows.append(row)
    return rows


def _predicted_without_acting_grasps(plan: dict[str, Any], problem: Problem,
                                     samples: int = 2000, seed: int = 0) -> float:
    """The robustness model's plan probability with the acting robots' grasps (on tools or on
    the acted part) left out of the chains: the prediction that matches ``acting_grasp="weld"``."""
    from lgpforce import robust
    from lgpforce.verify import PlanRobots

    model = Perturbation.of(problem)
    rctx = robust._Context(problem, plan, model, PlanRobots(plan, problem))
    ctx = _Ctx(plan, problem)
    operations = plan.get("forceful_operations", [])
    by_k: dict[int, list[tuple[dict[str, Any], int | None]]] = {}
    for i, op in enumerate(operations):
        acting = {o.robot for o in _operator_parts(ctx, op["keyframe"])[0]}
        for j in op["chain"]:
            if j["type"] == "grasp" and j["name"].split()[0] in acting:
                continue
            by_k.setdefault(op["keyframe"], []).append((j, i))
    for c in plan.get("holding_chains", []):
        by_k.setdefault(c["keyframe"], []).append((c, None))
    p = 1.0
    for k, joints in sorted(by_k.items()):
        est = robust.operator_estimate(joints, operations, k, "", model,
                                       np.random.default_rng([seed, k]), samples, rctx)
        p *= est.probability
    return p


def paper_table(rows: list[PaperRow], samples: int, seed: int) -> str:
    """The markdown table of :func:`paper_experiments`."""
    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.2f}"

    lines = ["| experiment | plan | predicted P | simulated | rigid acting grasp: predicted "
             "| rigid acting grasp: simulated | nominal run | most frequent sample failures |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        if not r.solved:
            lines.append(f"| {r.group} | {r.label} | - | - | - | - | - | {r.note} |")
            continue
        label = f"{r.label}, {r.note}" if r.note else r.label
        lines.append(f"| {r.group} | {label} | {f(r.predicted)} | {f(r.simulated)} | "
                     f"{f(r.predicted_rigid)} | {f(r.rigid)} | {r.nominal} | "
                     f"{r.failures or '-'} |")
    lines += ["", f"{samples} perturbed parameter sets per operator, seed {seed}; a plan's "
              "rate is the product of its operators' rates. Produced by "
              "`python -m lgpforce.simulate paper --samples "
              f"{samples} --out docs/execution.md`."]
    return "\n".join(lines)


BEGIN, END = "<!-- simulate paper: begin -->", "<!-- simulate paper: end -->"


def main(argv: list[str] | None = None) -> int:
    """``python -m lgpforce.simulate paper [--samples N] [--seed S] [--out docs/execution.md]``:
    the predicted-vs-simulated table of the paper's experiments (between the markers of
    ``--out``, or printed)."""
    parser = argparse.ArgumentParser(prog="python -m lgpforce.simulate")
    sub = parser.add_subparsers(dest="command", required=True)
    paper = sub.add_parser("paper", help="predicted vs simulated success of the paper's "
                                         "robustness experiments")
    paper.add_argument("--samples", type=int, default=100)
    paper.add_argument("--seed", type=int, default=0)
    paper.add_argument("--root", default=".")
    paper.add_argument("--out", metavar="FILE.md")
    from lgpforce.cli import add_simulate_parser

    add_simulate_parser(sub)
    args = parser.parse_args(argv)
    if args.command == "simulate":
        return int(args.func(args))
    rows = paper_experiments(args.root, args.samples, args.seed)
    table = paper_table(rows, args.samples, args.seed)
    if args.out:
        path = Path(args.out)
        text = path.read_text() if path.is_file() else ""
        if BEGIN in text and END in text:
            head, rest = text.split(BEGIN, 1)
            text = head + BEGIN + "\n" + table + "\n" + END + rest.split(END, 1)[1]
        else:
            text += f"\n{BEGIN}\n{table}\n{END}\n"
        path.write_text(text)
        print(f"table written to {path}")
    else:
        print(table)
    return 0


# --- command line -------------------------------------------------------------------------------


def cmd_simulate(args: argparse.Namespace) -> int:
    """``lgpforce simulate``: exit 0 every operator held in the nominal run, 1 one failed, 2 bad
    input."""
    from lgpforce.cli import load_solved_plan

    loaded = load_solved_plan(args, "simulated")
    if loaded is None:
        return 2
    plan, problem = loaded
    if args.perturb < 0:
        print(f"error: --perturb: expected a count >= 0, got {args.perturb}", file=sys.stderr)
        return 2
    report = simulate(plan, problem, args.perturb, args.seed, SimOptions(drive=args.drive))
    print(report.summary())
    doc = report.to_dict()
    if args.track:
        doc["tracking"] = track_trajectory(plan, problem)
        for r, v in doc["tracking"].items():
            print(f"  trajectory of {r}: {v['duration_s']:.1f} s, max tracking error "
                  f"{v['max_tracking_error_rad']:.4f} rad, max torque "
                  f"{v['max_torque_ratio']:.2f} of the limits (arm alone)")
    if args.mjcf:
        out = Path(args.mjcf)
        out.mkdir(parents=True, exist_ok=True)
        for o in report.operators:
            path = out / f"keyframe{o.keyframe}.xml"
            path.write_text(scene_xml(plan, problem, o.keyframe))
            print(f"  scene of keyframe {o.keyframe} written to {path}")
    if args.json:
        write_text(args.json, json.dumps(doc, indent=1, default=float) + "\n")
    return 0 if report.nominal_held else 1


if __name__ == "__main__":
    sys.exit(main())
