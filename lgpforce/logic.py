"""The symbolic layer: PDDL domains from ``skeletons/domains``, the symbolic task of a problem,
and skeleton enumeration.

A domain is ``core.pddl`` (pick-and-place, vises, contacts, the fixturing derived facts)
merged with the problem's domain file (``bottle.pddl``, ``nut.pddl``, ``cutting.pddl``),
parsed with the ``pddl`` package. Every symbolic action must have a constraint builder in
:mod:`lgpforce.operators` and every builder a symbolic action; a mismatch is a
:class:`DomainError` at load time. The first parameters of a symbolic action are the
builder's arguments; any further ones are symbolic only (the support a pick lifts from).

Skeletons are enumerated breadth-first by length: the reachable symbolic states are explored
once, each state's distance to the goal is computed backwards, and only action sequences that
can still reach the goal within the length budget are extended (symbolic dead ends pruned).
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from pddl import parse_domain
from pddl.logic.base import And, ExistsCondition, ForallCondition, Imply, Not, Or
from pddl.logic.predicates import DerivedPredicate, EqualTo, Predicate

from lgpforce import operators as ops
from lgpforce.cache import cache_file, write_atomically
from lgpforce.problem import Problem
from lgpforce.skeleton import Action, Skeleton

DOMAIN_DIR = Path(__file__).resolve().parents[1] / "skeletons" / "domains"
Atom = tuple[str, ...]


class DomainError(ValueError):
    """A symbolic domain that does not match the constraint builders, or cannot be read."""


@dataclass(frozen=True)
class SymbolicAction:
    name: str
    params: tuple[tuple[str, str], ...]  # (variable, type)
    precondition: object
    effect: object
    builder_arity: int


@dataclass
class SymbolicDomain:
    """A merged domain: types, actions, derived predicates."""

    name: str
    parents: dict[str, str | None]
    actions: dict[str, SymbolicAction]
    derived: list[DerivedPredicate]
    files: list[Path] = field(default_factory=list)

    def subtypes(self, t: str) -> set[str]:
        """``t`` and every type below it."""
        out = {t}
        changed = True
        while changed:
            changed = False
            for child, parent in self.parents.items():
                if parent in out and child not in out:
                    out.add(child)
                    changed = True
        return out


def _parse(path: Path) -> Any:
    """``pddl.parse_domain``, through the on-disk cache (building the parser takes ~0.5 s of
    every fresh process; a parsed domain loads in a millisecond), keyed by the file's text
    and the parser's version."""
    import pickle

    import pddl

    text = path.read_bytes()
    entry = cache_file("pddl", repr((str(path.resolve()), text,
                                     getattr(pddl, "__version__", ""))), ".pickle")
    if entry is not None and entry.exists():
        try:
            return pickle.loads(entry.read_bytes())  # noqa: S301 - our own cache entry
        except Exception:  # noqa: BLE001 - unreadable entry: parse again and overwrite
            pass
    parsed = parse_domain(str(path))
    if entry is not None:
        write_atomically(entry, pickle.dumps(parsed))
    return parsed


@lru_cache(maxsize=8)
def load_domain(domain: str, directory: Path = DOMAIN_DIR) -> SymbolicDomain:
    """Parse and merge ``core.pddl`` with ``<domain>.pddl``; check it against the builders."""
    files = [directory / "core.pddl", directory / f"{domain}.pddl"]
    parents: dict[str, str | None] = {}
    actions: dict[str, SymbolicAction] = {}
    derived: list[DerivedPredicate] = []
    registered = ops.operators(domain)
    for path in files:
        if not path.is_file():
            raise DomainError(f"symbolic domain file {path} not found")
        try:
            parsed = _parse(path)
        except Exception as exc:  # the parser raises several kinds; name the file
            raise DomainError(f"{path}: cannot parse the PDDL domain ({exc})") from None
        for t, parent in parsed.types.items():
            parents[str(t)] = str(parent) if parent is not None else None
        derived.extend(parsed.derived_predicates)
        for a in parsed.actions:
            if a.name in actions:
                raise DomainError(f"{path}: action {a.name!r} defined twice")
            builder = registered.get(a.name)
            if builder is None:
                raise DomainError(f"{path}: action {a.name!r} has no constraint builder in "
                                  f"domain {domain} (lgpforce.operators)")
            arity = len(builder.signature.required) + len(builder.signature.optional)
            params = tuple((str(v.name), next(iter(v.type_tags)) if v.type_tags else "object")
                           for v in a.parameters)
            if len(params) < arity:
                raise DomainError(f"{path}: action {a.name!r} has {len(params)} parameters, "
                                  f"its builder takes {arity}")
            actions[a.name] = SymbolicAction(a.name, params, a.precondition, a.effect, arity)
    missing = sorted(set(registered) - set(actions))
    if missing:
        raise DomainError(f"domain {domain}: constraint builders without a symbolic action: "
                          f"{', '.join(missing)} (add them to {files[-1].name})")
    return SymbolicDomain(domain, parents, actions, derived, files)


# --- the symbolic task of a problem -----------------------------------------------------------

#: A compiled formula: does it hold in these facts under this binding?
Holds = Callable[[set[Atom] | frozenset[Atom], dict[str, str]], bool]


#: A derived predicate compiled: every ground atom with its binding, and its condition.
Rule = tuple[list[tuple[Atom, dict[str, str]]], Holds]
#: Derived predicates evaluated together: whether they depend on themselves, and their rules.
Stratum = tuple[bool, list[Rule]]


@dataclass
class _Compiled:
    """A task's derived predicates, in strata (dependencies first), split into the static
    ones (no action changes what they depend on: derived once per set of static facts, the
    predicates of ``static_inputs``) and the fluent ones, and its actions (name, action,
    variables, the groundings applicable in given facts), formulas compiled."""

    static: list[Stratum]
    static_inputs: frozenset[str]
    fluent: list[Stratum]
    actions: list[tuple[str, SymbolicAction, tuple[str, ...],
                        Callable[[frozenset[Atom]], list[tuple[str, ...]]]]]


KIND_PREDICATES = {"weight", "beam", "pusher", "spanner", "knife", "vegetable", "cap", "bottle",
                   "nut", "bolt"}


@dataclass
class SymbolicTask:
    """Objects by type, the initial state and the goal of a problem."""

    domain: SymbolicDomain
    objects: dict[str, set[str]]  # type -> names (including subtypes)
    init: frozenset[Atom]
    goal: frozenset[Atom]
    forbid: frozenset[str]
    _closures: dict[frozenset[Atom], frozenset[Atom]] = field(
        default_factory=dict, init=False, repr=False, compare=False)
    _compiled_formulas: _Compiled | None = field(default=None, init=False, repr=False,
                                                 compare=False)
    _static_closures: dict[frozenset[Atom], frozenset[Atom]] = field(
        default_factory=dict, init=False, repr=False, compare=False)
    _successors: dict[frozenset[Atom], list[tuple[tuple[str, ...], frozenset[Atom]]]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def from_problem(cls, problem: Problem) -> SymbolicTask:
        """Derive the symbolic initial state and goal from the scene."""
        domain = load_domain(problem.domain)
        direct: dict[str, set[str]] = {"robot": set(), "item": set(), "surface": set(),
                                       "vise": set(), "rcontact": set(), "gfamily": set()}
        atoms: set[Atom] = set()
        for r in problem.robots:
            direct["robot"].add(r.name)
            atoms.add(("handempty", r.name))
            for contact in r.contacts:
                direct["rcontact"].add(contact)
                atoms.add(("has-contact", r.name, contact))
        direct["gfamily"] |= {"side", "top"}
        direct["surface"] |= {s.name for s in problem.surfaces}
        for v in problem.vises:
            direct["vise"].add(v.name)
        for o in problem.objects:
            direct["item"].add(o.name)
            if o.movable:
                atoms.add(("movable", o.name))
            for g in o.grasps:
                atoms.add(("graspable", o.name, g))
            if o.kind in KIND_PREDICATES:
                atoms.add((o.kind, o.name))
            if o.attached is not None:
                atoms.add(("attached", o.name, o.attached.to))
            elif o.on is not None:
                atoms.add(("on", o.name, o.on))
        for v in problem.vises:
            if v.closed:
                atoms.add(("closed", v.name))
                for o in problem.objects:
                    if o.on == v.name:
                        atoms.add(("clamped", o.name, v.name))
        objects = {t: set() for t in domain.parents}
        for t, names in direct.items():
            for parent in _ancestors(domain, t):
                objects.setdefault(parent, set()).update(names)
        objects.setdefault("object", set()).update(*direct.values())
        goal = set()
        for fact in problem.task.goal:
            words = fact.split()
            goal.add((words[0].lower(), *words[1:]))
        return cls(domain, objects, frozenset(atoms), frozenset(goal),
                   frozenset(problem.task.forbid))

    # --- semantics ----------------------------------------------------------------------

    def closure(self, state: frozenset[Atom]) -> frozenset[Atom]:
        """``state`` with every derived fact added (the fixpoint of each stratum in turn);
        memoised per state, the static derived facts per set of static facts."""
        known = self._closures.get(state)
        if known is not None:
            return known
        compiled = self._compiled()
        inputs = frozenset(a for a in state if a[0] in compiled.static_inputs)
        static = self._static_closures.get(inputs)
        if static is None:
            static = self._static_closures[inputs] = frozenset(
                _fixpoint(set(inputs), compiled.static) - inputs)
        out = self._closures[state] = frozenset(_fixpoint(set(state) | static,
                                                          compiled.fluent))
        return out

    def _compiled(self) -> _Compiled:
        """The domain's formulas compiled against this task's objects (built once)."""
        if self._compiled_formulas is None:
            rules: dict[str, Rule] = {}
            uses: dict[str, set[str]] = {}
            for dp in self.domain.derived:
                name = str(dp.predicate.name)
                terms = [(str(t.name), next(iter(t.type_tags))) for t in dp.predicate.terms]
                variables = tuple(v for v, _t in terms)
                rules[name] = ([((name, *values), dict(zip(variables, values, strict=True)))
                                for values in self._groundings([t for _v, t in terms])],
                               self._compile(dp.condition))
                uses[name] = _predicates(dp.condition)
            changed = {str(lit.argument.name if isinstance(lit, Not) else lit.name)
                       for a in self.domain.actions.values()
                       for lit in (a.effect.operands if isinstance(a.effect, And)
                                   else (a.effect,))}
            actions = []
            for name in sorted(self.domain.actions):
                if name in self.forbid:
                    continue
                a = self.domain.actions[name]
                variables = tuple(v for v, _t in a.params)
                actions.append((name, a, variables,
                                self._applicable(variables, [t for _v, t in a.params],
                                                 a.precondition)))
            static, inputs, fluent = _strata(rules, uses, changed)
            self._compiled_formulas = _Compiled(static, inputs, fluent, actions)
        return self._compiled_formulas

    def _groundings(self, types: list[str]) -> list[tuple[str, ...]]:
        """Every tuple of objects of these types, in sorted order."""
        return list(itertools.product(*(sorted(self.objects.get(t, ())) for t in types)))

    def _applicable(self, variables: tuple[str, ...], types: list[str], precondition: object
                    ) -> Callable[[frozenset[Atom]], list[tuple[str, ...]]]:
        """The groundings of ``variables`` (in :meth:`_groundings` order) under which
        ``precondition`` holds in given facts. A conjunct is tested as soon as its variables
        are bound, so a false one prunes every grounding that extends the binding: the same
        groundings as testing each in turn, as the facts do not change meanwhile."""
        conjuncts = precondition.operands if isinstance(precondition, And) else (precondition,)
        position = {v: i for i, v in enumerate(variables)}
        stage: list[list[Holds]] = [[] for _ in range(len(variables) + 1)]
        for f in conjuncts:
            used = [position[v] for v in _mentions(f) if v in position]
            stage[max(used) + 1 if used else 0].append(self._compile(f))
        domains = [sorted(self.objects.get(t, ())) for t in types]

        def applicable(facts: frozenset[Atom]) -> list[tuple[str, ...]]:
            out: list[tuple[str, ...]] = []
            binding: dict[str, str] = {}

            def extend(i: int) -> None:
                if i == len(variables):
                    out.append(tuple(binding[v] for v in variables))
                    return
                for value in domains[i]:
                    binding[variables[i]] = value
                    if all(test(facts, binding) for test in stage[i + 1]):
                        extend(i + 1)
                binding.pop(variables[i], None)

            if all(test(facts, binding) for test in stage[0]):
                extend(0)
            return out

        return applicable

    def _compile(self, f: object) -> Holds:
        """A PDDL formula as a function of the facts and a variable binding (names not bound
        stand for themselves: constants)."""
        if isinstance(f, Predicate):
            # plain strings: the parser's name type hashes in Python, ~5x slower
            name, terms = str(f.name), tuple(str(t.name) for t in f.terms)
            return lambda facts, b: (name, *map(b.get, terms, terms)) in facts
        if isinstance(f, And | Or):
            parts = [self._compile(o) for o in f.operands]
            if isinstance(f, And):
                return lambda facts, b: all(p(facts, b) for p in parts)
            return lambda facts, b: any(p(facts, b) for p in parts)
        if isinstance(f, Not):
            inner = self._compile(f.argument)
            return lambda facts, b: not inner(facts, b)
        if isinstance(f, Imply):
            premise, conclusion = (self._compile(o) for o in f.operands)
            return lambda facts, b: not premise(facts, b) or conclusion(facts, b)
        if isinstance(f, EqualTo):
            left, right = (str(f.left.name), str(f.left)), (str(f.right.name), str(f.right))
            return lambda facts, b: b.get(*left) == b.get(*right)
        if isinstance(f, ExistsCondition | ForallCondition):
            names = tuple(str(v.name) for v in f.variables)
            combos = [dict(zip(names, c, strict=True)) for c in
                      self._groundings([next(iter(v.type_tags)) for v in f.variables])]
            inner = self._compile(f.condition)
            test = any if isinstance(f, ExistsCondition) else all
            return lambda facts, b: test(inner(facts, {**b, **c}) for c in combos)
        raise DomainError(f"unsupported PDDL formula {f!r}")

    def _apply(self, effect: object, state: frozenset[Atom], b: dict[str, str]
               ) -> frozenset[Atom]:
        adds, dels = set(), set()
        literals = effect.operands if isinstance(effect, And) else (effect,)
        for lit in literals:
            if isinstance(lit, Not):
                p = lit.argument
                dels.add((str(p.name), *(b[str(t.name)] for t in p.terms)))
            else:
                adds.add((str(lit.name), *(b[str(t.name)] for t in lit.terms)))
        return frozenset((state - dels) | adds)

    def successors(self, state: frozenset[Atom]) -> list[tuple[tuple[str, ...],
                                                              frozenset[Atom]]]:
        """Every applicable ground action (name and all its arguments) and its next state;
        memoised per state."""
        known = self._successors.get(state)
        if known is not None:
            return known
        facts = self.closure(state)
        out = self._successors[state] = []
        for name, a, variables, applicable in self._compiled().actions:
            for values in applicable(facts):
                b = dict(zip(variables, values, strict=True))
                out.append(((name, *values), self._apply(a.effect, state, b)))
        return out

    def reached(self, state: frozenset[Atom]) -> bool:
        return self.goal <= self.closure(state)

    def to_action(self, ground: tuple[str, ...]) -> Action:
        """The skeleton action (builder arguments only) of a ground symbolic action."""
        a = self.domain.actions[ground[0]]
        return Action(ground[0], tuple(ground[1:1 + a.builder_arity]))


@dataclass
class Enumeration:
    """Candidate skeletons in search order, with the symbolic pruning statistics."""

    candidates: list[Skeleton]
    states: int
    dead_ends: int
    shortest: int | None
    truncated: bool


@dataclass
class StateGraph:
    """The reachable symbolic states (up to a depth) and their distances to the goal."""

    init: frozenset[Atom]
    edges: dict[frozenset[Atom], list[tuple[tuple[str, ...], frozenset[Atom]]]]
    dist: dict[frozenset[Atom], int]

    @property
    def dead_ends(self) -> int:
        return sum(1 for s in self.edges if s not in self.dist)


def state_graph(task: SymbolicTask, max_length: int) -> StateGraph:
    """Explore the states breadth-first, then the goal distances backwards."""
    init = task.init
    edges: dict[frozenset[Atom], list[tuple[tuple[str, ...], frozenset[Atom]]]] = {}
    depth = {init: 0}
    queue = deque([init])
    while queue:
        s = queue.popleft()
        if depth[s] >= max_length or task.reached(s):
            edges[s] = []
            continue
        edges[s] = task.successors(s)
        for _a, t in edges[s]:
            if t not in depth:
                depth[t] = depth[s] + 1
                queue.append(t)
    dist: dict[frozenset[Atom], int] = {s: 0 for s in edges if task.reached(s)}
    reverse: dict[frozenset[Atom], list[frozenset[Atom]]] = {}
    for s, succ in edges.items():
        for _a, t in succ:
            reverse.setdefault(t, []).append(s)
    queue = deque(dist)
    while queue:
        t = queue.popleft()
        for s in reverse.get(t, ()):
            if s not in dist:
                dist[s] = dist[t] + 1
                queue.append(s)
    return StateGraph(init, edges, dist)


def iter_skeletons(task: SymbolicTask, graph: StateGraph, max_length: int
                   ) -> Iterator[Skeleton]:
    """Skeletons reaching the goal, breadth-first by length (ties in action order), lazily:
    length ``L + 1`` is only enumerated once every skeleton of length ``L`` was taken. States
    from which the goal cannot be reached within the remaining length are never entered; no
    skeleton revisits a state or reaches the goal before its end."""
    shortest = graph.dist.get(graph.init)
    if shortest is None:
        return
    for length in range(shortest, max_length + 1):
        yield from _skeletons_of_length(task, graph, length)


def deepening_skeletons(task: SymbolicTask, shortest: int, max_length: int
                        ) -> Iterator[Skeleton]:
    """The skeletons of :func:`iter_skeletons`, in the same order, from a state graph
    explored only as deep as the current length (:func:`shortest_length` gives the first):
    a search that stops at a short plan never explores the longer ones' states. The graph
    of depth ``L`` holds every state and edge of a skeleton of length ``L`` and the same
    goal distances along it, so each length gives the same skeletons as the deepest graph."""
    for length in range(shortest, max_length + 1):
        yield from _skeletons_of_length(task, state_graph(task, length), length)


def shortest_length(task: SymbolicTask, max_length: int) -> int | None:
    """The fewest actions that reach the goal symbolically (None: more than ``max_length``),
    the state graph deepened one action at a time."""
    for length in range(max_length + 1):
        graph = state_graph(task, length)
        if graph.init in graph.dist:
            return graph.dist[graph.init]
    return None


def _skeletons_of_length(task: SymbolicTask, graph: StateGraph, length: int
                         ) -> Iterator[Skeleton]:
    """The skeletons of exactly ``length`` actions through ``graph`` (at least that deep),
    depth first in action order."""
    stack: list[tuple[frozenset[Atom], tuple, frozenset]] = [
        (graph.init, (), frozenset({graph.init}))]
    while stack:
        s, path, seen = stack.pop()
        if len(path) == length:
            if task.reached(s):
                yield Skeleton(tuple(task.to_action(a) for a in path))
            continue
        if task.reached(s):
            continue
        for a, t in reversed(graph.edges.get(s, [])):
            if t in seen or graph.dist.get(t, 10**9) > length - len(path) - 1:
                continue
            stack.append((t, (*path, a), seen | {t}))


def enumerate_skeletons(task: SymbolicTask, max_length: int,
                        limit: int = 5000) -> Enumeration:
    """The first ``limit`` skeletons of :func:`iter_skeletons`, with pruning statistics."""
    graph = state_graph(task, max_length)
    out: list[Skeleton] = []
    truncated = False
    for sk in iter_skeletons(task, graph, max_length):
        if len(out) >= limit:
            truncated = True
            break
        out.append(sk)
    return Enumeration(out, len(graph.edges), graph.dead_ends, graph.dist.get(graph.init),
                       truncated)


def _fixpoint(facts: set[Atom], strata: list[Stratum]) -> set[Atom]:
    """``facts`` with the atoms of every stratum added, in order: one pass for a stratum
    that does not depend on itself, passes until nothing is added for one that does."""
    for recursive, rules in strata:
        added = True
        while added:
            added = False
            for groundings, holds in rules:
                for atom, binding in groundings:
                    if atom not in facts and holds(facts, binding):
                        facts.add(atom)
                        added = recursive
    return facts


def _strata(rules: dict[str, Rule], uses: dict[str, set[str]], changed: set[str]
            ) -> tuple[list[Stratum], frozenset[str], list[Stratum]]:
    """The derived predicates in strata, each after the ones it depends on (mutually
    recursive ones together, in domain order otherwise): the static strata (nothing they
    depend on, directly or through other derived predicates, is changed by an action),
    the base predicates those read, and the fluent strata."""
    below = {n: {m for m in uses[n] if m in rules} for n in rules}
    grown = True
    while grown:  # transitively
        grown = False
        for n in rules:
            more = set().union(*(below[m] for m in below[n])) - below[n]
            if more:
                below[n] |= more
                grown = True
    reads = {n: set().union(uses[n], *(uses[m] for m in below[n])) for n in rules}
    static_names = {n for n in rules if not reads[n] & changed}
    static: list[Stratum] = []
    fluent: list[Stratum] = []
    done: set[str] = set()
    while len(done) < len(rules):
        name = next(n for n in rules if n not in done
                    and all(m in done or n in below[m] for m in below[n]))
        group = [n for n in rules if n == name or (n in below[name] and name in below[n])]
        (static if name in static_names else fluent).append(
            (name in below[name], [rules[n] for n in group]))
        done.update(group)
    inputs = frozenset().union(*(reads[n] for n in static_names)) - set(rules)
    return static, inputs, fluent


def _predicates(f: object) -> set[str]:
    """The names of the predicates a PDDL formula mentions."""
    return _collect(f, lambda p: {str(p.name)}, lambda _e: set())


def _mentions(f: object) -> set[str]:
    """Every term name a PDDL formula mentions (its free variables among them)."""
    return _collect(f, lambda p: {str(t.name) for t in p.terms},
                    lambda e: {str(e.left.name), str(e.right.name)})


def _collect(f: object, predicate: Callable[[Predicate], set[str]],
             equal: Callable[[EqualTo], set[str]]) -> set[str]:
    """The union over a PDDL formula's atoms of ``predicate`` (of a predicate) or ``equal``
    (of an equality)."""
    if isinstance(f, Predicate):
        return predicate(f)
    if isinstance(f, EqualTo):
        return equal(f)
    if isinstance(f, Not):
        return _collect(f.argument, predicate, equal)
    if isinstance(f, ExistsCondition | ForallCondition):
        return _collect(f.condition, predicate, equal)
    if isinstance(f, And | Or | Imply):
        return set().union(*(_collect(o, predicate, equal) for o in f.operands))
    raise DomainError(f"unsupported PDDL formula {f!r}")


def _ancestors(domain: SymbolicDomain, t: str) -> list[str]:
    out = [t]
    while domain.parents.get(out[-1]):
        out.append(domain.parents[out[-1]])
    return out
