"""The plan certificate: a versioned JSON file with every number an independent checker needs.

Format 1 is documented in ``docs/plan-format.md``. :func:`certificate` turns a solved (or
failed) :class:`~lgpforce.nlp.SolveResult` into the dictionary; :func:`save` /
:func:`load` write and read it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from lgpforce import linsolve
from lgpforce import mechanics as mech
from lgpforce.nlp import ChainJoint, Compiler, SolveResult
from lgpforce.scene import GRASP_FRAME
from lgpforce.skeleton import Action
from lgpforce.spatial import homogeneous, inverse, pose_to_list

if TYPE_CHECKING:
    from lgpforce.problem import Problem

FORMAT = 1
_SYMBOLIC = (ca.SX, ca.DM, ca.MX)


class _Ref(int):
    """Index of an expression in a :class:`_Batch` (distinct from plain integers)."""


class _Batch:
    """Collects CasADi expressions and evaluates them all at the solution in one call."""

    def __init__(self, c: Compiler, x: np.ndarray):
        self.c, self.x = c, x
        self.exprs: list[Any] = []
        self.shapes: list[tuple[int, int]] = []

    def add(self, expr: Any) -> int:
        e = ca.SX(expr) if not isinstance(expr, ca.SX) else expr
        self.exprs.append(ca.vec(e))
        self.shapes.append(e.shape)
        return _Ref(len(self.exprs) - 1)

    def run(self) -> list[np.ndarray]:
        f = ca.Function("certificate", [self.c.x], self.exprs)
        out = f(self.x)
        out = out if isinstance(out, list | tuple) else [out]
        return [np.array(v).reshape(shape, order="F") for v, shape in zip(out, self.shapes,
                                                                           strict=True)]


def _num(v: Any) -> Any:
    a = np.asarray(v, dtype=float)
    return float(a.reshape(-1)[0]) if a.size == 1 else a.reshape(-1).tolist()


def _action_args(c: Compiler, action: Action) -> dict[str, str]:
    from lgpforce.operators import operator

    op = operator(c.problem.domain, action.name)
    kinds = (*op.signature.required, *op.signature.optional) if op else ()
    out: dict[str, str] = {}
    for i, arg in enumerate(action.args):
        key = kinds[i] if i < len(kinds) else f"arg{i}"
        if key in out:
            key = f"{key}{i}"
        out[key] = arg
    return out


def certificate(result: SolveResult, timing: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON-ready plan certificate of a solve (format 1)."""
    c = result.compiler
    if c.lean:
        raise ValueError("a lean compile (Compiler.lean, for the bounds) has no certificate: "
                         "certify the whole program's result")
    problem = c.problem
    doc: dict[str, Any] = {
        "format": FORMAT,
        "status": "solved" if result.success else "infeasible",
        "problem": {"name": problem.name, "file": problem.source, "domain": problem.domain},
        "cost": None,
        "success_probability": None,
        "timing": {"total_seconds": result.seconds, "skeletons_tried": 1,
                   "bounds": {"sequence": 1}, "nlp": {
                       "variables": result.n_variables, "constraints": result.n_constraints,
                       "iterations": result.iterations, "attempts": result.attempts,
                       "ipopt_status": result.status, "reused": result.reused,
                       "linear_solver": linsolve.name()}}
        | (timing or {}),
        "skeleton": [{"action": a.name, "args": _action_args(c, a)}
                     for a in c.skeleton.actions],
        "skeleton_text": str(c.skeleton),
        "robots": [],
        "keyframes": [],
        "forceful_operations": [],
        "holding_chains": [],
        "violations": [str(v) for v in result.violations],
    }
    for name, info in c.scene.robots.items():
        doc["robots"].append({
            "name": name, "urdf": info.urdf, "model": problem.robot(name).model,
            "base": pose_to_list(info.base), "joint_names": info.joint_names,
            "finger_opening": info.finger_opening, "grasp_frame": GRASP_FRAME,
            "torque_limits": info.torque_limit.tolist(),
            "lower": np.asarray(info.kin.lower).tolist(),
            "upper": np.asarray(info.kin.upper).tolist()})
    if result.x is None:
        return doc

    batch = _Batch(c, result.x)
    kf_refs = []
    for kf in c.keyframes:
        q_refs = {r: batch.add(q if not isinstance(q, np.ndarray) else ca.DM(q))
                  for r, q in kf.q.items()}
        tcp_refs = {}
        for r, q in kf.q.items():
            R, p = c.scene.robots[r].kin.frame_pose(q if not isinstance(q, np.ndarray)
                                                    else ca.DM(q), GRASP_FRAME)
            tcp_refs[r] = (batch.add(R), batch.add(p))
        pose_refs = {o: (batch.add(R), batch.add(p)) for o, (R, p) in kf.poses.items()}
        kf_refs.append((kf, q_refs, tcp_refs, pose_refs))
    op_refs = []
    for op in c.operations:
        joints = [(j, _joint_refs(batch, j)) for j in op.joints]
        op_refs.append((op, batch.add(op.exerted), batch.add(op.exerted_local),
                        batch.add(op.task_frame[0]), batch.add(op.task_frame[1]),
                        {k: batch.add(v) for k, v in op.decision.items()
                         if not isinstance(v, str)}, joints))
    carry_refs = [(k, j, _joint_refs(batch, j)) for k, j in c.carry_joints]
    values = batch.run()

    def T(refs: tuple[int, int]) -> np.ndarray:
        return homogeneous(values[refs[0]], values[refs[1]].reshape(3))

    for kf, q_refs, tcp_refs, pose_refs in kf_refs:
        objects = {}
        for name, refs in pose_refs.items():
            att = dict(kf.attachments[name])
            entry: dict[str, Any] = {"pose": pose_to_list(T(refs))}
            if att["kind"] == "held":
                rel = inverse(T(tcp_refs[att["robot"]])) @ T(refs)
                entry["attached"] = {"kind": "held", "robot": att["robot"],
                                     "frame": att["frame"], "grasp": att["grasp"],
                                     "relative_pose": pose_to_list(rel),
                                     "resting_on": att.get("on")}
            elif att["kind"] == "attached":
                entry["attached"] = {"kind": "attached", "to": att["to"],
                                     "relative_pose": pose_to_list(att["rel"])}
            elif att["kind"] == "vise":
                entry["attached"] = {"kind": "vise", "vise": att["vise"]}
            else:
                entry["attached"] = {"kind": "resting", "on": att["on"]}
            objects[name] = entry
        doc["keyframes"].append({
            "index": kf.index, "action": kf.action,
            "q": {r: values[i].reshape(-1).tolist() for r, i in q_refs.items()},
            "objects": objects,
            "vises": {v: {"closed_on": held} for v, held in kf.vise_closed.items()}})
    for op, i_ex, i_loc, i_R, i_p, dec, joints in op_refs:
        doc["forceful_operations"].append({
            "keyframe": op.keyframe, "action": op.action, "operation": op.name,
            "task_wrench": op.task_wrench,
            "task_frame": pose_to_list(homogeneous(values[i_R], values[i_p].reshape(3))),
            "exerted_wrench_world": _num(values[i_ex]),
            "exerted_wrench_local": _num(values[i_loc]),
            "decision": {k: _num(values[v]) for k, v in dec.items()}
            | {k: v for k, v in op.decision.items() if isinstance(v, str)},
            "chain": [_joint_doc(j, refs, values) for j, refs in joints]})
    for k, j, refs in carry_refs:
        doc["holding_chains"].append({"keyframe": k} | _joint_doc(j, refs, values))
    n = len(c.keyframes)
    doc["trajectory"] = {
        "method": "keyframes only (the path level has not run: an infeasible plan, or one "
                  "solved without paths)",
        "robots": {r: [doc["keyframes"][i]["q"][r] for i in range(n)] for r in c.scene.robots}}
    return doc


def _joint_refs(batch: _Batch, j: ChainJoint) -> dict[str, Any]:
    refs: dict[str, Any] = {"R": batch.add(j.frame[0]), "p": batch.add(j.frame[1]),
                            "transmitted": batch.add(j.transmitted.expr()),
                            "local": batch.add(j.wrench_local), "value": batch.add(j.value),
                            "terms": [(lbl, sign, batch.add(w),
                                       {k: batch.add(v) if isinstance(v, _SYMBOLIC) else v
                                        for k, v in meta.items()})
                                      for lbl, sign, w, meta in j.transmitted.terms]}
    refs["params"] = {k: batch.add(v) if isinstance(v, _SYMBOLIC) else v
                      for k, v in j.params.items()}
    refs["extra"] = {k: batch.add(v) for k, v in j.extra.items()}
    return refs


def _joint_doc(j: ChainJoint, refs: dict[str, Any], values: list[np.ndarray]) -> dict[str, Any]:
    def val(v: Any) -> Any:
        if isinstance(v, _Ref):
            return _num(values[v])
        if isinstance(v, np.ndarray):
            return v.tolist()
        return v

    params = {k: val(v) for k, v in refs["params"].items()}
    out: dict[str, Any] = {
        "name": j.name, "type": j.kind,
        "frame": pose_to_list(homogeneous(values[refs["R"]], values[refs["p"]].reshape(3))),
        "parameters": params,
        "transmitted_wrench_world": _num(values[refs["transmitted"]]),
        "wrench": _num(values[refs["local"]]),
        "value": _num(values[refs["value"]]),
        "load_terms": [{"label": lbl, "sign": sign, "wrench_world": _num(values[w]),
                        **{k: val(v) for k, v in meta.items()}}
                       for lbl, sign, w, meta in refs["terms"]],
    }
    if j.kind == mech.JointKind.ROBOT_JOINTS.value:
        out["tau"] = _num(values[refs["extra"]["tau"]])
        out["wrench_frame"] = "grasp frame origin, world-aligned axes"
        out["limit"] = 1.0
    elif j.kind == mech.JointKind.PATCH.value:
        out["parameters"]["lambda"] = _num(values[refs["extra"]["lambda"]])
        out["limit"] = 1e-6
    else:
        out["limit"] = 1.0
    out["stable"] = bool(out["value"] <= out["limit"] * (1 + 1e-6) + 1e-9)
    return out


def save(doc: dict[str, Any], path: str | Path) -> None:
    """Write a certificate as pretty JSON."""
    from lgpforce.outputs import write_text

    write_text(path, json.dumps(doc, indent=1, allow_nan=True) + "\n")


def load(path: str | Path) -> dict[str, Any]:
    """Read a certificate, checking its format version."""
    try:
        doc = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc}); expected a plan certificate") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file; expected a plan certificate") from None
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a JSON object (a plan certificate), got "
                         f"{type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise ValueError(f"{path}: plan format {doc.get('format')!r}, expected {FORMAT}")
    return doc


def mismatch(plan: dict[str, Any], problem: Problem) -> str | None:
    """Why ``plan`` cannot be a plan of ``problem`` (None if it can): another domain, or a
    robot, object, vise or task operation the plan names and the problem does not have."""
    made_for = plan.get("problem") or {}
    domain = made_for.get("domain")
    if domain is not None and domain != problem.domain:
        return (f"the plan is for the {domain} domain, the problem {problem.name!r} for the "
                f"{problem.domain} domain")
    keyframes = plan.get("keyframes") or []
    named = {
        "robot": ({r.get("name") for r in plan.get("robots") or []}
                  | {r for kf in keyframes for r in kf.get("q") or {}},
                  {r.name for r in problem.robots}),
        "object": ({o for kf in keyframes for o in kf.get("objects") or {}},
                   {o.name for o in problem.objects}),
        "vise": ({v for kf in keyframes for v in kf.get("vises") or {}},
                 {v.name for v in problem.vises}),
        "task operation": ({op.get("operation") for op in plan.get("forceful_operations") or []},
                           set(problem.task.operations)),
    }
    for kind, (used, known) in named.items():
        missing = sorted(str(n) for n in used - known)
        if missing:
            return (f"the plan names the {kind} {missing[0]!r}, which problem {problem.name!r} "
                    f"does not have (the plan was made for {made_for.get('name')!r})")
    return None
