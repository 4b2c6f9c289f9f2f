"""lgpforce: a Logic-Geometric-Programming planner for multi-stage forceful manipulation.

The Python API in one place::

    import lgpforce
    problem = lgpforce.load_problem("problems/bottle_fixturing_two_arms.yaml")
    result = lgpforce.solve_skeleton(problem, "pick left bottle; grasp_twist right cap bottle;"
                                              " remove_cap right cap bottle")
    lgpforce.save_plan(result.plan, "plan.json")
"""

from lgpforce.nlp import CompileError, Compiler, SolveOptions
from lgpforce.operators import register_operator
from lgpforce.plan import load as load_plan
from lgpforce.plan import save as save_plan
from lgpforce.planner import PlanResult, solve_skeleton
from lgpforce.problem import Problem, ProblemError, load_problem
from lgpforce.skeleton import Action, Skeleton, SkeletonError, parse_skeleton
from lgpforce.verify import VerifyReport, verify

__version__ = "0.1.0"

__all__ = [
    "Action", "CompileError", "Compiler", "PlanResult", "Problem", "ProblemError", "Skeleton",
    "SkeletonError", "SolveOptions", "VerifyReport", "load_plan", "load_problem",
    "parse_skeleton", "register_operator", "save_plan", "solve_skeleton", "verify",
]
