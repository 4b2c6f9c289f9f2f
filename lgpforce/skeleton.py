"""Plan skeletons: ordered symbolic actions with arguments, as Python objects or text.

Text form: actions separated by ``;`` or new lines, each ``name arg1 arg2 ...``; ``#``
starts a comment. Example::

    pick left bottle; place left bottle vise; close_vise vise bottle

Arguments are checked against the operator's signature and the problem's scene by
:func:`check_skeleton`; errors are :class:`SkeletonError` with the action's position.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from lgpforce.problem import Problem

#: Argument kinds an operator signature may use, with what they must name in the scene.
ARG_KINDS = ("robot", "object", "support", "vise", "contact", "grasp")


class SkeletonError(ValueError):
    """A skeleton that does not fit the operators or the scene."""


@dataclass(frozen=True)
class Action:
    """One symbolic action: operator name and its arguments."""

    name: str
    args: tuple[str, ...]

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise SkeletonError(f"action name: expected an operator name such as 'pick', got "
                                f"{self.name!r}")
        if isinstance(self.args, str):
            raise SkeletonError(f"action {self.name}: args: expected a list of names, got the "
                                f"text {self.args!r} (write {tuple(self.args.split())!r})")
        if not all(isinstance(a, str) and a for a in self.args):
            raise SkeletonError(f"action {self.name}: args: expected names (text), got "
                                f"{tuple(self.args)!r}")
        object.__setattr__(self, "args", tuple(self.args))

    def __str__(self) -> str:
        return " ".join((self.name, *self.args))


@dataclass(frozen=True)
class Skeleton:
    """An ordered list of actions."""

    actions: tuple[Action, ...]

    def __post_init__(self) -> None:
        if isinstance(self.actions, str):
            raise SkeletonError("Skeleton: expected Action objects; for text use "
                                f"Skeleton.of({self.actions!r}) or parse_skeleton")
        wrong = next((a for a in self.actions if not isinstance(a, Action)), None)
        if wrong is not None:
            raise SkeletonError(f"Skeleton: expected Action objects, got {wrong!r}; for text "
                                "use Skeleton.of or parse_skeleton")
        object.__setattr__(self, "actions", tuple(self.actions))

    def __str__(self) -> str:
        return "; ".join(str(a) for a in self.actions)

    def __len__(self) -> int:
        return len(self.actions)

    @classmethod
    def of(cls, *actions: str | Action) -> Skeleton:
        """Build from action strings or :class:`Action` objects."""
        out = []
        for a in actions:
            out.extend(parse_skeleton(a).actions if isinstance(a, str) else [a])
        return cls(tuple(out))


def parse_skeleton(text: str) -> Skeleton:
    """Parse the text form (``;`` or newline separated actions; ``#`` starts a comment to the
    end of its line)."""
    if not isinstance(text, str):
        raise SkeletonError(f"expected the skeleton's text, got {type(text).__name__}")
    actions = []
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        for part in line.split(";"):
            words = part.split()
            if words:
                actions.append(Action(words[0], tuple(words[1:])))
    if not actions:
        raise SkeletonError("empty skeleton: expected actions like 'pick left bottle'")
    return Skeleton(tuple(actions))


def load_skeleton(source: str | os.PathLike) -> Skeleton:
    """A skeleton from a file path (``skeletons/*.txt``, a ``str`` or a ``Path``) or from the
    text itself."""
    if isinstance(source, os.PathLike):
        source = os.fspath(source)
    if not isinstance(source, str):
        raise SkeletonError(f"expected a skeleton: its text, a skeletons/*.txt path or a "
                            f"Skeleton, got {type(source).__name__}")
    path = Path(source)
    if len(source) < 300 and "\n" not in source and path.suffix == ".txt":
        if not path.is_file():
            raise SkeletonError(f"skeleton file {source!r} not found")
        return parse_skeleton(path.read_text())
    return parse_skeleton(source)


@dataclass(frozen=True)
class Signature:
    """Parameter kinds of an operator; ``optional`` trailing kinds may be left out."""

    required: tuple[str, ...]
    optional: tuple[str, ...] = ()

    def usage(self, name: str) -> str:
        req = " ".join(f"<{k}>" for k in self.required)
        opt = " ".join(f"[<{k}>]" for k in self.optional)
        return " ".join(x for x in (name, req, opt) if x)


def _names(problem: Problem, kind: str) -> set[str]:
    if kind == "robot":
        return {r.name for r in problem.robots}
    if kind == "object":
        return {o.name for o in problem.objects}
    if kind == "vise":
        return {v.name for v in problem.vises}
    if kind == "support":
        return ({s.name for s in problem.surfaces} | {v.name for v in problem.vises}
                | {o.name for o in problem.objects})
    if kind == "contact":
        return {"palm", "fingertips"}
    if kind == "grasp":
        return {"side", "top"}
    raise ValueError(kind)


def check_skeleton(skeleton: Skeleton, problem: Problem,
                   signature_of: Callable[[str], Signature | None],
                   known: Sequence[str]) -> None:
    """Raise :class:`SkeletonError` unless every action names a known operator with valid args."""
    for i, action in enumerate(skeleton.actions, start=1):
        where = f"action {i} ({action})"
        sig = signature_of(action.name)
        if sig is None:
            raise SkeletonError(f"{where}: unknown action {action.name!r} for domain "
                                f"{problem.domain}; known: {', '.join(sorted(known))}")
        n = len(action.args)
        if not len(sig.required) <= n <= len(sig.required) + len(sig.optional):
            raise SkeletonError(f"{where}: expected {sig.usage(action.name)} "
                                f"({len(sig.required)} argument(s)), got {n}")
        for arg, kind in zip(action.args, (*sig.required, *sig.optional), strict=False):
            if arg not in _names(problem, kind):
                choices = ", ".join(sorted(_names(problem, kind))) or "none in this problem"
                raise SkeletonError(f"{where}: {arg!r} is not a known {kind} (expected one of "
                                    f"{choices})")
        if action.name in problem.task.forbid:
            raise SkeletonError(f"{where}: the problem forbids {action.name!r} (task.forbid)")
