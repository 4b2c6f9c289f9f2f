"""The scene of a problem as the planner uses it: arm kinematics, shapes, supports.

Built once per problem from the typed :class:`~lgpforce.problem.Problem`; stateless after.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from lgpforce.kinematics import ArmKinematics
from lgpforce.problem import Box, Cylinder, Object, Problem, root_object, shape_height, world_pose
from lgpforce.robots import load_arm

#: Neutral Panda configuration (example-robot-data "qready"), rad.
PANDA_NEUTRAL = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785])
GRASP_FRAME = "panda_hand_tcp"
HAND_FRAME = "panda_hand"


@dataclass
class RobotInfo:
    """One arm: kinematics with its base, limits and its contacts."""

    name: str
    kin: ArmKinematics
    home: np.ndarray
    torque_limit: np.ndarray
    max_opening: float
    urdf: str
    finger_opening: float
    base: np.ndarray
    joint_names: list[str] = field(default_factory=list)


@dataclass
class Scene:
    """A problem with its robots loaded and its geometry precomputed."""

    problem: Problem
    robots: dict[str, RobotInfo]
    initial_poses: dict[str, np.ndarray]

    @classmethod
    def from_problem(cls, problem: Problem) -> Scene:
        """Load every robot model and compute the objects' initial world poses."""
        from lgpforce.robots import robot_urdf

        robots: dict[str, RobotInfo] = {}
        for r in problem.robots:
            model = load_arm(r.model, r.finger_opening)
            base = r.base.matrix()
            kin = ArmKinematics(model, pin.SE3(base[:3, :3], base[:3, 3]))
            home = np.array(r.home, dtype=float) if r.home is not None else PANDA_NEUTRAL.copy()
            limit = (np.array(r.torque_limits, dtype=float) if r.torque_limits is not None
                     else np.asarray(kin.torque_limit, dtype=float))
            robots[r.name] = RobotInfo(
                name=r.name, kin=kin, home=home, torque_limit=limit,
                max_opening=2 * 0.04, urdf=str(robot_urdf(r.model)),
                finger_opening=r.finger_opening, base=base, joint_names=list(kin.joint_names))
        poses = {o.name: world_pose(problem, o.name) for o in problem.objects}
        return cls(problem=problem, robots=robots, initial_poses=poses)

    def object(self, name: str) -> Object:
        return self.problem.object(name)

    def root(self, name: str) -> str:
        """The object at the root of ``name``'s attachment chain (cap -> bottle)."""
        return root_object(self.problem, name)

    def attached_children(self, name: str) -> list[str]:
        """Every object rigidly attached (transitively) to ``name``."""
        out: list[str] = []
        for o in self.problem.objects:
            if o.attached is not None and o.attached.to == name:
                out += [o.name, *self.attached_children(o.name)]
        return out

    def relative_attachment(self, name: str) -> np.ndarray:
        """Pose of ``name`` in its root object's frame."""
        obj = self.object(name)
        T = np.eye(4)
        while obj.attached is not None:
            T = obj.attached.pose.matrix() @ T
            obj = self.object(obj.attached.to)
        return T


def footprint_discs(obj: Object) -> tuple[np.ndarray, float]:
    """Discs (centres in the object frame, common radius) covering the object's footprint."""
    shape = obj.shape
    if isinstance(shape, Cylinder):
        return np.zeros((1, 2)), shape.radius
    sx, sy = shape.size[0], shape.size[1]
    long_x = sx >= sy
    length, width = (sx, sy) if long_x else (sy, sx)
    n = max(1, int(np.ceil(length / width)))
    spacing = length / n
    centres = -length / 2 + spacing * (np.arange(n) + 0.5)
    radius = 0.5 * float(np.hypot(spacing, width))
    pts = np.column_stack([centres, np.zeros(n)]) if long_x else np.column_stack(
        [np.zeros(n), centres])
    return pts, radius


def height(obj: Object) -> float:
    """Object height along its z axis [m]."""
    return shape_height(obj.shape)


def box_corners(obj: Object) -> np.ndarray:
    """The four bottom corners of a box object in its frame (4, 3)."""
    assert isinstance(obj.shape, Box)
    hx, hy = obj.shape.size[0] / 2, obj.shape.size[1] / 2
    return np.array([[hx, hy, 0.0], [-hx, hy, 0.0], [-hx, -hy, 0.0], [hx, -hy, 0.0]])
