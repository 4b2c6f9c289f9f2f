"""Robustness: the perturbation model, Monte Carlo success probabilities and plan costs.

An operator succeeds when every chain joint loaded at its keyframe (the forceful operation's
chain and any object carried there) stays stable. Under the model of the problem's
``uncertainty`` section (the paper's appendix by default), each sample perturbs:

* the friction coefficient of every frictional joint, ``mu + U[-d, d]`` (clipped at 0);
* the task wrench of every operation, ``x U[lo, hi]`` — one factor per operation, shared by
  all its joints; the robot's own extra force is a command and is not scaled, and a grasp's
  share of a load it holds with a support scales with the task wrench;
* the contact frame of every frictional joint, ``U[-a, a]`` along both tangent axes
  (``a = frame_offset_grasp`` for robot grasps, ``frame_offset_other`` otherwise), which
  moves the point the load's moment is taken about, and the contact radius is recomputed:
  the largest pad circle at the moved centre that stays on the contacted face,
  ``r' = min(r, max(e, r) - |delta|)`` with ``e`` the distance from the nominal centre to the
  face's edge along the tangent axes (a nominal pad wider than its face counts as whole, as
  in the nominal model).

Masses and the robots' torque limits are known exactly. ``P[success]`` of an operator is the
fraction of samples in which every joint holds; its cost is ``-log P`` (``inf`` for 0), a
plan's cost the sum over operators. Everything is vectorised over samples except the corner
patch equilibrium (one exact NNLS per sample, ~20 us).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from lgpforce import mechanics as mech
from lgpforce.kinematics import numeric_frame_jacobian, numeric_gravity
from lgpforce.problem import Box, Cylinder, Problem, Uncertainty, shape_height
from lgpforce.spatial import list_to_pose

#: z of the two-sided 95% normal quantile (Wilson score interval).
Z95 = 1.959963984540054
#: Stability verdict tolerance on the limit-surface and torque values.
VALUE_TOL = 1e-9
#: Joint kinds held by a robot grasp (frame offset ``frame_offset_grasp``).
GRASP_KINDS = frozenset({mech.JointKind.GRASP.value})


@dataclass(frozen=True)
class Perturbation:
    """The perturbation model: friction ``+-friction``, task wrench ``x [lo, hi]``, frame
    offsets ``+-offset_grasp`` (robot grasps) / ``+-offset_other`` (everything else)."""

    friction: float = 0.1
    wrench_scale: tuple[float, float] = (0.5, 1.5)
    offset_grasp: float = 0.005
    offset_other: float = 0.010
    samples: int = 2000

    @classmethod
    def of(cls, problem: Problem) -> Perturbation:
        """The model of a problem's ``uncertainty`` section."""
        u: Uncertainty = problem.uncertainty
        return cls(u.friction, (float(u.wrench_scale[0]), float(u.wrench_scale[1])),
                   u.frame_offset_grasp, u.frame_offset_other, u.samples)

    def offset(self, kind: str) -> float:
        return self.offset_grasp if kind in GRASP_KINDS else self.offset_other


@dataclass
class OperatorEstimate:
    """Monte Carlo estimate for one operator (one keyframe's chains)."""

    keyframe: int
    action: str
    samples: int
    successes: int
    joints: list[str]
    failure_rates: dict[str, float]

    @property
    def probability(self) -> float:
        return self.successes / self.samples if self.samples else 1.0

    @property
    def interval(self) -> tuple[float, float]:
        """95% Wilson score interval of the success probability."""
        return wilson_interval(self.successes, self.samples)

    @property
    def cost(self) -> float:
        return cost_of(self.probability)

    @property
    def weakest(self) -> str | None:
        """The joint that fails most often (None if none ever fails)."""
        if not self.failure_rates:
            return None
        name, rate = max(self.failure_rates.items(), key=lambda kv: kv[1])
        return name if rate > 0 else None

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.interval
        return {"keyframe": self.keyframe, "action": self.action, "samples": self.samples,
                "successes": self.successes, "probability": self.probability,
                "interval": [lo, hi], "cost": _json_cost(self.cost),
                "cost_interval": [_json_cost(cost_of(hi)), _json_cost(cost_of(lo))],
                "joints": self.joints, "weakest": self.weakest,
                "failure_rates": self.failure_rates}


@dataclass
class PlanEstimate:
    """Monte Carlo certification of a whole plan."""

    operators: list[OperatorEstimate] = field(default_factory=list)
    seed: int = 0
    samples: int = 0
    seconds: float = 0.0
    model: Perturbation = field(default_factory=Perturbation)

    @property
    def cost(self) -> float:
        return float(sum(op.cost for op in self.operators))

    @property
    def probability(self) -> float:
        return float(np.prod([op.probability for op in self.operators])) if self.operators \
            else 1.0

    @property
    def cost_interval(self) -> tuple[float, float]:
        """Sum of the operators' cost intervals (each from its 95% Wilson interval)."""
        lo = sum(cost_of(op.interval[1]) for op in self.operators)
        hi = sum(cost_of(op.interval[0]) for op in self.operators)
        return float(lo), float(hi)

    @property
    def weakest(self) -> str | None:
        worst = max(self.operators, key=lambda op: op.cost, default=None)
        if worst is None or worst.weakest is None:
            return None
        return f"{worst.weakest} at keyframe {worst.keyframe} ({worst.action})"

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.cost_interval
        return {"method": "monte carlo", "samples_per_operator": self.samples,
                "seed": self.seed, "seconds": round(self.seconds, 4),
                "cost": _json_cost(self.cost), "cost_interval": [_json_cost(lo), _json_cost(hi)],
                "success_probability": self.probability,
                "model": {"friction": self.model.friction,
                          "wrench_scale": list(self.model.wrench_scale),
                          "frame_offset_grasp": self.model.offset_grasp,
                          "frame_offset_other": self.model.offset_other},
                "operators": [op.to_dict() for op in self.operators]}


def cost_of(probability: float) -> float:
    """``-log P``; ``inf`` for ``P = 0``."""
    return math.inf if probability <= 0.0 else max(0.0, -math.log(probability))


def format_cost(cost: float) -> str:
    """A cost for people: ``inf`` prints as ``infinity``."""
    return "infinity" if math.isinf(cost) else f"{cost:.3f}"


def _json_cost(cost: float) -> float | str:
    return "infinity" if math.isinf(cost) else cost


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return lo, hi


# --- geometry of the contacted face ------------------------------------------------------


def _exit_distance(shape: Box | Cylinder, p: np.ndarray, t: np.ndarray) -> float:
    """How far one can move from ``p`` (object frame, inside or on the solid) along ``t``
    before leaving the upright solid (bottom-centre frame)."""
    h = shape_height(shape)
    if isinstance(shape, Box):
        lo = np.array([-shape.size[0] / 2, -shape.size[1] / 2, 0.0])
        hi = np.array([shape.size[0] / 2, shape.size[1] / 2, h])
        axes = range(3)
    else:
        lo, hi = np.array([0.0, 0.0, 0.0]), np.array([0.0, 0.0, h])
        axes = (2,)
    best = math.inf
    for i in axes:
        if abs(t[i]) > 1e-9:
            bound = hi[i] if t[i] > 0 else lo[i]
            best = min(best, max(0.0, (bound - p[i]) / t[i]))
    if isinstance(shape, Cylinder):
        a = t[0] ** 2 + t[1] ** 2
        if a > 1e-12:
            b = 2 * (p[0] * t[0] + p[1] * t[1])
            c = p[0] ** 2 + p[1] ** 2 - shape.radius ** 2
            disc = max(0.0, b * b - 4 * a * c)
            best = min(best, max(0.0, (-b + math.sqrt(disc)) / (2 * a)))
    return best


def edge_distance(shape: Box | Cylinder, T_obj: np.ndarray, F: np.ndarray) -> float:
    """Distance from the joint frame's origin to the edge of the contacted face, along the
    frame's tangent axes x and z (its y axis is the contact normal)."""
    R_o, p_o = T_obj[:3, :3], T_obj[:3, 3]
    p = R_o.T @ (F[:3, 3] - p_o)
    out = math.inf
    for axis in (0, 2):
        t = R_o.T @ F[:3, axis]
        out = min(out, _exit_distance(shape, p, t), _exit_distance(shape, p, -t))
    return out


# --- Monte Carlo -------------------------------------------------------------------------


@dataclass
class _Context:
    """What evaluating the joints of one plan needs: robots, poses, operations."""

    problem: Problem
    plan: dict[str, Any]
    model: Perturbation
    robots: Any  # verify.PlanRobots, built lazily

    def pose(self, keyframe: int, name: str) -> np.ndarray:
        return list_to_pose(self.plan["keyframes"][keyframe]["objects"][name]["pose"])

    def q(self, keyframe: int, robot: str) -> np.ndarray:
        return np.asarray(self.plan["keyframes"][keyframe]["q"][robot], float)


def _task_world(op: dict[str, Any]) -> np.ndarray:
    F = list_to_pose(op["task_frame"])
    return mech.transform_wrench(F[:3, :3], F[:3, 3], np.asarray(op["task_wrench"], float))


def sample_loads(joint: dict[str, Any], operations: list[dict[str, Any]],
                 scales: dict[int, np.ndarray], n: int, owner: int | None) -> np.ndarray:
    """The transmitted world wrench of ``joint`` in each sample (n, 6): task wrenches scaled,
    extra forces and weights as planned."""
    total = np.zeros((n, 6))
    for term in joint["load_terms"]:
        w = np.asarray(term["wrench_world"], float)
        sign = float(term["sign"])
        kind = term.get("kind")
        if kind == "exerted":
            i = int(term["operation"])
            task = _task_world(operations[i])
            extra = w - task
            s = scales.get(i, np.ones(n))
            total += sign * (extra[None, :] + s[:, None] * task[None, :])
        elif kind == "shared" and owner is not None:
            total += sign * scales.get(owner, np.ones(n))[:, None] * w[None, :]
        else:
            total += sign * w[None, :]
    return total


def joint_stable(joint: dict[str, Any], loads: np.ndarray, rng: np.random.Generator,
                 ctx: _Context | None, keyframe: int,
                 model: Perturbation) -> np.ndarray:
    """Per-sample stability (bool, n) of one certificate chain joint under the perturbation
    model, given its sampled loads. Draws the joint's own friction and frame offsets."""
    n = loads.shape[0]
    kind = joint["type"]
    params = joint["parameters"]
    if kind == mech.JointKind.ROBOT_JOINTS.value:
        robot = params["robot"]
        q = ctx.q(keyframe, robot)
        rob = ctx.robots
        F = list_to_pose(joint["frame"])
        J = numeric_frame_jacobian(rob.models[robot], q, rob.frames[robot], rob.bases[robot])
        g = numeric_gravity(rob.models[robot], q, rob.bases[robot])
        p = F[:3, 3]
        w_tcp = loads.copy()
        w_tcp[:, 3:] = loads[:, 3:] - np.cross(p[None, :], loads[:, :3])
        tau = w_tcp @ J + g[None, :]
        value = np.max(np.abs(tau) / np.asarray(params["tau_limit"], float)[None, :], axis=1)
        return value <= 1.0 + VALUE_TOL
    mu = np.maximum(float(params["mu"]) + rng.uniform(-model.friction, model.friction, n), 0.0)
    a = model.offset(kind)
    delta = rng.uniform(-a, a, (n, 2))
    F = list_to_pose(joint["frame"])
    R, p = F[:3, :3], F[:3, 3]
    if kind == mech.JointKind.PATCH.value:
        corners = np.asarray(params["corners"], float).reshape(-1, 3)
        shift = np.zeros((n, 1, 3))
        shift[:, 0, :2] = delta
        return mech.patch_feasible_batch(corners[None] + shift, np.array([0.0, 0.0, 1.0]), mu,
                                         -loads)
    # circular patch at the moved frame
    moved = p[None, :] + delta[:, :1] * R[:, 0][None, :] + delta[:, 1:] * R[:, 2][None, :]
    f_local = loads[:, :3] @ R
    m_local = (loads[:, 3:] - np.cross(moved, loads[:, :3])) @ R
    w_local = np.hstack([f_local, m_local])
    prescribed = kind in (mech.JointKind.GRASP.value, mech.JointKind.VISE.value)
    N = np.full(n, float(params["N"])) if prescribed else w_local[:, 1]
    r = float(params["r"])
    body = params.get("body")
    edge = params.get("edge")  # given directly (synthetic chains) or from the body's face
    if edge is None and body is not None and ctx is not None:
        edge = edge_distance(ctx.problem.object(body).shape, ctx.pose(keyframe, body), F)
    if edge is not None:
        # the nominal contact counts as a full pad even on a face narrower than the pad (the
        # nominal model's own assumption); the offset takes away what crosses the face edge
        r = np.clip(np.minimum(r, max(float(edge), r) - np.linalg.norm(delta, axis=1)), 0.0,
                    None)
    # a pad pushed off its face (r' -> 0) holds no twist: the tiny radius says so
    value = mech.limit_surface_value(w_local, mu, N, np.maximum(r, 1e-12),
                                     mech.PADS[mech.JointKind(kind)])
    return value <= 1.0 + VALUE_TOL


def operator_estimate(joints: list[tuple[dict[str, Any], int | None]],
                      operations: list[dict[str, Any]], keyframe: int, action: str,
                      model: Perturbation, rng: np.random.Generator, n: int,
                      ctx: _Context | None = None) -> OperatorEstimate:
    """Monte Carlo success probability of one operator: ``joints`` are its chain joints, each
    with the index of the operation whose chain it belongs to (None for a holding chain)."""
    owners = sorted({i for _j, i in joints if i is not None})
    scales = {i: rng.uniform(model.wrench_scale[0], model.wrench_scale[1], n) for i in owners}
    ok = np.ones(n, bool)
    rates: dict[str, float] = {}
    names = []
    for joint, owner in joints:
        loads = sample_loads(joint, operations, scales, n, owner)
        stable = joint_stable(joint, loads, rng, ctx, keyframe, model)
        label = joint["name"]
        if label in rates and owner is not None:  # the same joint in two stages
            label = f"{label} ({operations[owner]['operation']})"
        while label in rates:
            label += "'"
        rates[label] = float(1.0 - stable.mean())
        names.append(label)
        ok &= stable
    return OperatorEstimate(keyframe, action, n, int(ok.sum()), names, rates)


def certify(plan: dict[str, Any], problem: Problem, samples: int | None = None,
            seed: int = 0, model: Perturbation | None = None) -> PlanEstimate:
    """Monte Carlo certification of a solved plan certificate: one estimate per operator
    that loads a chain (forceful operations and carried objects), same seed same numbers."""
    from lgpforce.verify import PlanRobots

    start = time.perf_counter()
    model = model or Perturbation.of(problem)
    n = int(samples or model.samples)
    ctx = _Context(problem, plan, model, PlanRobots(plan, problem))
    operations = plan.get("forceful_operations", [])
    by_keyframe: dict[int, list[tuple[dict[str, Any], int | None]]] = {}
    for i, op in enumerate(operations):
        by_keyframe.setdefault(op["keyframe"], []).extend((j, i) for j in op["chain"])
    for chain in plan.get("holding_chains", []):
        by_keyframe.setdefault(chain["keyframe"], []).append((chain, None))
    out = PlanEstimate(seed=seed, samples=n, model=model)
    for k in sorted(by_keyframe):
        rng = np.random.default_rng([seed, k])
        action = plan["keyframes"][k]["action"]
        out.operators.append(operator_estimate(by_keyframe[k], operations, k, action, model,
                                               rng, n, ctx))
    out.seconds = time.perf_counter() - start
    return out


def attach(plan: dict[str, Any], estimate: PlanEstimate, margin: float = 0.0) -> None:
    """Write an estimate into a certificate (``cost``, ``success_probability``,
    ``robustness``)."""
    plan["cost"] = _json_cost(estimate.cost)
    plan["success_probability"] = estimate.probability
    plan["robustness"] = estimate.to_dict() | {"margin": margin}


def plan_cost(plan: dict[str, Any]) -> float:
    """The certified cost recorded in a certificate (``inf`` if none or infinite)."""
    cost = plan.get("cost")
    if cost is None or cost == "infinity":
        return math.inf
    return float(cost)


# --- chance-constraint margins ----------------------------------------------------------


def margin_for(threshold: float, forceful_operations: int) -> float:
    """The margin level ``kappa`` in [0, 1] the NLP's tightened constraints use for a plan
    cost threshold: the threshold is split evenly between the forceful operations, each
    wanting ``p = exp(-threshold / m)``, and every uniform parameter is taken at its ``p``
    quantile on its harmful side, ``kappa = 2 p - 1`` (so ``kappa = 1`` is the worst case of
    the model). The Monte Carlo estimate, not this level, decides acceptance."""
    if math.isinf(threshold):
        return 0.0
    m = max(1, forceful_operations)
    p = math.exp(-max(threshold, 0.0) / m)
    return float(min(1.0, max(0.0, 2.0 * p - 1.0)))


class MarginLadder:
    """The margin levels tried for one skeleton under a cost threshold. First the nominal
    program (level 0): a plan that already certifies within the threshold needs nothing
    tighter, and if the nominal program is infeasible so is every tightened one (they only
    add constraints). Then :func:`margin_for` (0.5 if that is ~0), then bisection on
    ``[0, 1]`` — lower after an infeasible program (the tightened constraints ask too much),
    higher after a plan whose certified cost is still above the threshold. The margins are a
    heuristic; the Monte Carlo cost, not the level, decides. At most ``tries`` levels."""

    def __init__(self, threshold: float, forceful_operations: int, tries: int = 4):
        self.target = margin_for(threshold, forceful_operations)
        self.level = 0.0
        self.lo, self.hi = 0.0, 1.0
        self.left = tries - 1
        self.tried = [0.0]

    def after(self, too_costly: bool) -> float | None:
        """The next level after the current one ended infeasible (``too_costly=False``) or
        above the threshold (``True``); None when nothing is left to try."""
        if self.left <= 0:
            return None
        if self.tried == [0.0]:  # after the nominal program
            if not too_costly:
                return None
            # the threshold's level, or (when it asks for no margin, yet the nominal plan is
            # too costly) the middle of the range
            nxt = self.target if self.target >= 0.05 else 0.5
        elif too_costly:
            self.lo = self.level
            nxt = 1.0 if self.hi >= 1.0 and self.level >= 0.5 else 0.5 * (self.level + self.hi)
        else:
            self.hi = self.level
            nxt = 0.5 * (self.lo + self.level)
        if min(abs(nxt - t) for t in self.tried) < 0.05:
            return None  # the bisection has converged
        self.left -= 1
        self.level = nxt
        self.tried.append(nxt)
        return nxt
