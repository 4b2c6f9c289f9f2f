"""lgpforce: a Logic-Geometric-Programming planner for multi-stage forceful manipulation.

The Python API in one place::

    import lgpforce
    problem = lgpforce.load_problem("problems/bottle_fixturing_two_arms.yaml")
    result = lgpforce.solve_skeleton(problem, "pick left bottle; grasp_twist right cap bottle;"
                                              " remove_cap right cap bottle")
    lgpforce.save_plan(result.plan, "plan.json")
"""

from __future__ import annotations

import importlib
import sys
import types
from typing import Any

from lgpforce.cache import source_digest as _source_digest

__version__ = "0.1.0"

#: The digest of lgpforce's source files when the package was imported, before any of its
#: modules: the code this process runs, unless a file has changed since (which the stamped
#: path functions check before they record anything, ``lgpforce.path``).
SOURCE_DIGEST = _source_digest()

#: The public names and the modules they live in. They are imported on first use (PEP 562),
#: so that ``import lgpforce.<light module>`` does not pull in CasADi, Pinocchio and coal:
#: ``lgpforce solve`` starts its path worker (``lgpforce.path_worker``) before those imports.
_EXPORTS = {
    "CompileError": "lgpforce.nlp", "Compiler": "lgpforce.nlp", "SolveOptions": "lgpforce.nlp",
    "register_operator": "lgpforce.operators",
    "load_plan": ("lgpforce.plan", "load"), "save_plan": ("lgpforce.plan", "save"),
    "PlanResult": "lgpforce.planner", "solve_skeleton": "lgpforce.planner",
    "Problem": "lgpforce.problem", "ProblemError": "lgpforce.problem",
    "load_problem": "lgpforce.problem",
    "Action": "lgpforce.skeleton", "Skeleton": "lgpforce.skeleton",
    "SkeletonError": "lgpforce.skeleton", "parse_skeleton": "lgpforce.skeleton",
    "VerifyReport": "lgpforce.verify", "verify": "lgpforce.verify",
}


def __getattr__(name: str) -> Any:
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'lgpforce' has no attribute {name!r}")
    module, attr = where if isinstance(where, tuple) else (where, name)
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """The package module. ``verify`` names both a submodule and the package's function:
    importing the submodule would set the package's attribute to the module, hiding the
    function, so that assignment is dropped (the module stays in ``sys.modules``)."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in _EXPORTS and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


__all__ = [
    "Action", "CompileError", "Compiler", "PlanResult", "Problem", "ProblemError", "Skeleton",
    "SkeletonError", "SolveOptions", "VerifyReport", "load_plan", "load_problem",
    "parse_skeleton", "register_operator", "save_plan", "solve_skeleton", "verify",
]
