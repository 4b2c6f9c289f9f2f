"""Robot loading: URDF lookup in ``example-robot-data`` and reduced Pinocchio arm models.

The planner treats the gripper fingers as rigid: every joint whose name contains
``"finger"`` is locked at a fixed opening with :func:`pinocchio.buildReducedModel`,
so the Panda arm model has ``nq == 7``. Loaded models are cached per
``(URDF path, finger opening)``; the public functions always return copies, so
callers may mutate what they get.
"""

from __future__ import annotations

import functools
import importlib.metadata
import math
import os
import pathlib
import sysconfig

import numpy as np
import pinocchio as pin

__all__ = [
    "ROBOT_MODELS",
    "RobotModelError",
    "example_robot_data_share",
    "finger_joint_names",
    "load_arm",
    "load_arm_with_collision",
    "load_arm_with_geometry",
    "load_urdf_model",
    "robot_urdf",
]

#: Named robot models: name -> URDF path relative to the example-robot-data ``share`` folder.
ROBOT_MODELS: dict[str, str] = {
    "panda": "example-robot-data/robots/panda_description/urdf/panda.urdf",
}

#: Joints whose name contains this substring are locked by :func:`load_arm`.
FINGER_JOINT_MARKER = "finger"


class RobotModelError(ValueError):
    """A robot model name, URDF path or loading parameter is invalid."""


def _expected_models() -> str:
    names = ", ".join(sorted(ROBOT_MODELS))
    return f"expected one of {names}, or a path to an existing .urdf file"


@functools.lru_cache(maxsize=1)
def example_robot_data_share() -> pathlib.Path:
    """Return the ``share`` folder of the installed ``example-robot-data`` distribution.

    It contains ``example-robot-data/robots/...``, so giving it to Pinocchio as a
    package directory resolves ``package://example-robot-data/...`` mesh URIs. Looked up
    where the distribution's wheel puts it (its cmeel prefix, or a plain ``share``) before
    its file list is read (about 1,000 entries: 8 ms of every fresh process).
    """
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        dist = None
    share = (_share_under([pathlib.Path(str(dist.locate_file("")))]) if dist is not None
             else None) or _share_from_files()
    if share is not None:
        return share
    # Fallback: a cmeel prefix or a plain prefix in the interpreter's site folders.
    share = _share_under([pathlib.Path(sysconfig.get_paths()[key])
                          for key in ("purelib", "platlib", "data")])
    if share is not None:
        return share
    raise RobotModelError(
        "cannot find the example-robot-data 'share' folder: expected the "
        "'example-robot-data' package to be installed (pip install example-robot-data)"
    )


def _share_under(bases: list[pathlib.Path]) -> pathlib.Path | None:
    """The first ``cmeel.prefix/share`` or ``share`` folder under ``bases`` that holds the
    example-robot-data robots, or None."""
    for base in bases:
        for share in (base / "cmeel.prefix" / "share", base / "share"):
            if (share / "example-robot-data" / "robots").is_dir():
                return share
    return None


def _share_from_files() -> pathlib.Path | None:
    """The ``share`` folder from the distribution's list of installed files, or None."""
    try:
        files = importlib.metadata.files("example-robot-data") or []
    except importlib.metadata.PackageNotFoundError:
        files = []
    for f in files:
        parts = pathlib.PurePosixPath(str(f)).parts
        if "example-robot-data" in parts and "share" in parts:
            idx = parts.index("share")
            if idx + 1 < len(parts) and parts[idx + 1] == "example-robot-data":
                located = pathlib.Path(str(f.locate()))
                share = located.parents[len(parts) - idx - 2]
                if (share / "example-robot-data").is_dir():
                    return share
    return None


def robot_urdf(model: str | os.PathLike[str]) -> pathlib.Path:
    """Resolve a robot model name (e.g. ``"panda"``) or a ``.urdf`` path to a URDF file."""
    if isinstance(model, str) and model in ROBOT_MODELS:
        path = example_robot_data_share() / ROBOT_MODELS[model]
        if not path.is_file():
            raise RobotModelError(
                f"robot model {model!r} should be at {path} but the file is missing: "
                "expected a complete example-robot-data installation"
            )
        return path
    if not isinstance(model, str | os.PathLike):
        raise RobotModelError(
            f"robot model must be a string, got {type(model).__name__}: {_expected_models()}"
        )
    text = os.fspath(model)
    if text.lower().endswith(".urdf"):
        path = pathlib.Path(text).expanduser()
        if not path.is_file():
            raise RobotModelError(f"URDF file not found: {text!r}: {_expected_models()}")
        return path.resolve()
    raise RobotModelError(f"unknown robot model {text!r}: {_expected_models()}")


def _package_dirs(urdf: pathlib.Path) -> list[str]:
    """Package directories for mesh lookup: example-robot-data's share, then URDF ancestors."""
    dirs: list[str] = []
    try:
        dirs.append(str(example_robot_data_share()))
    except RobotModelError:
        pass
    dirs.extend(str(p) for p in list(urdf.parents)[:3])
    return dirs


@functools.lru_cache(maxsize=16)
def _full_model(path: str) -> pin.Model:
    try:
        return pin.buildModelFromUrdf(path)
    except (RuntimeError, ValueError) as exc:
        raise RobotModelError(f"cannot parse URDF {path!r}: {exc}") from exc


@functools.lru_cache(maxsize=8)
def _full_models_with_geometry(path: str) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
    dirs = _package_dirs(pathlib.Path(path))
    try:
        model, collision, visual = pin.buildModelsFromUrdf(path, dirs)
    except (RuntimeError, ValueError) as exc:
        raise RobotModelError(
            f"cannot load URDF {path!r} with its meshes (package dirs {dirs}): {exc}"
        ) from exc
    return model, collision, visual


@functools.lru_cache(maxsize=8)
def _full_models_with_collision(path: str) -> tuple[pin.Model, pin.GeometryModel]:
    dirs = _package_dirs(pathlib.Path(path))
    try:
        model, collision = pin.buildModelsFromUrdf(path, dirs,
                                                   geometry_types=pin.GeometryType.COLLISION)
    except (RuntimeError, ValueError) as exc:
        raise RobotModelError(
            f"cannot load URDF {path!r} with its collision meshes (package dirs {dirs}): {exc}"
        ) from exc
    return model, collision


def load_urdf_model(model: str | os.PathLike[str] = "panda") -> pin.Model:
    """Return the full (unreduced) Pinocchio model of a robot, fingers included."""
    return _full_model(str(robot_urdf(model))).copy()


def finger_joint_names(model: pin.Model) -> list[str]:
    """Names of the joints :func:`load_arm` locks: every joint whose name contains 'finger'."""
    return [n for n in list(model.names)[1:] if FINGER_JOINT_MARKER in n]


def _lock_configuration(model: pin.Model, finger_opening: float) -> tuple[list[int], np.ndarray]:
    """Joint ids to lock and the reference configuration with the fingers at the opening."""
    if isinstance(finger_opening, bool) or not isinstance(
        finger_opening, int | float | np.floating | np.integer
    ):
        raise RobotModelError(
            f"finger_opening must be a number in metres, got {type(finger_opening).__name__}"
        )
    opening = float(finger_opening)
    if not math.isfinite(opening) or opening < 0.0:
        raise RobotModelError(
            f"finger_opening {finger_opening!r} is invalid: expected a finite opening >= 0 "
            "(metres per finger)"
        )
    q_ref = pin.neutral(model)
    ids: list[int] = []
    for name in finger_joint_names(model):
        jid = model.getJointId(name)
        joint = model.joints[jid]
        if joint.nq != 1:
            raise RobotModelError(
                f"finger joint {name!r} has {joint.nq} configuration variables: expected a "
                "1-DoF prismatic or revolute finger joint"
            )
        lo = float(model.lowerPositionLimit[joint.idx_q])
        hi = float(model.upperPositionLimit[joint.idx_q])
        if not (max(lo, 0.0) - 1e-12 <= opening <= hi + 1e-12):
            raise RobotModelError(
                f"finger_opening {opening} is outside the range of joint {name!r}: expected "
                f"{max(lo, 0.0)} <= finger_opening <= {hi} (metres per finger)"
            )
        q_ref[joint.idx_q] = opening
        ids.append(jid)
    return ids, q_ref


@functools.lru_cache(maxsize=16)
def _reduced_model(path: str, finger_opening: float) -> pin.Model:
    full = _full_model(path)
    ids, q_ref = _lock_configuration(full, finger_opening)
    if not ids:
        return full.copy()
    return pin.buildReducedModel(full, ids, q_ref)


@functools.lru_cache(maxsize=8)
def _reduced_models_with_geometry(
    path: str, finger_opening: float
) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
    full, collision, visual = _full_models_with_geometry(path)
    ids, q_ref = _lock_configuration(full, finger_opening)
    if not ids:
        return full.copy(), collision.copy(), visual.copy()
    reduced, geoms = pin.buildReducedModel(full, [collision, visual], ids, q_ref)
    return reduced, geoms[0], geoms[1]


def load_arm(model: str | os.PathLike[str] = "panda", finger_opening: float = 0.04) -> pin.Model:
    """Load an arm with every joint named ``*finger*`` locked at ``finger_opening``.

    ``finger_opening`` is the position of each finger joint (metres per finger for the
    Panda, ``0 <= finger_opening <= 0.04``). For the Panda the result has ``nq == 7``.
    Raises :class:`RobotModelError` for an unknown model or an invalid opening.
    """
    path = str(robot_urdf(model))
    full = _full_model(path)
    _lock_configuration(full, finger_opening)  # validate before touching the cache
    return _reduced_model(path, float(finger_opening)).copy()


@functools.lru_cache(maxsize=8)
def _reduced_models_with_collision(path: str, finger_opening: float
                                   ) -> tuple[pin.Model, pin.GeometryModel]:
    full, collision = _full_models_with_collision(path)
    ids, q_ref = _lock_configuration(full, finger_opening)
    if not ids:
        return full.copy(), collision.copy()
    reduced, geom = pin.buildReducedModel(full, collision, ids, q_ref)
    return reduced, geom


def load_arm_with_collision(model: str | os.PathLike[str] = "panda",
                            finger_opening: float = 0.04
                            ) -> tuple[pin.Model, pin.GeometryModel]:
    """Like :func:`load_arm_with_geometry` without the visual meshes (their loading takes
    ~50 times longer than the collision meshes'): the reduced model and its collision
    geometry."""
    path = str(robot_urdf(model))
    full = _full_model(path)
    _lock_configuration(full, finger_opening)
    reduced, collision = _reduced_models_with_collision(path, float(finger_opening))
    return reduced.copy(), collision.copy()


def load_arm_with_geometry(
    model: str | os.PathLike[str] = "panda", finger_opening: float = 0.04
) -> tuple[pin.Model, pin.GeometryModel, pin.GeometryModel]:
    """Like :func:`load_arm`, also returning the reduced (collision, visual) geometry models.

    Meshes are resolved through the example-robot-data ``share`` folder (and the URDF's
    parent folders for user URDFs).
    """
    path = str(robot_urdf(model))
    full = _full_model(path)
    _lock_configuration(full, finger_opening)
    reduced, collision, visual = _reduced_models_with_geometry(path, float(finger_opening))
    return reduced.copy(), collision.copy(), visual.copy()
