"""Symbolic helpers evaluated through a CasADi function traced once per argument layout.

Building an SX expression from Python costs 30-90 µs per CasADi call on this stack (CasADi
3.8's overloaded SWIG dispatch, whatever the size of the operands), so a helper such as
:func:`lgpforce.spatial.orientation_residual` pays for its ~35 calls every time a skeleton
is compiled. :func:`traced` wraps such a helper: the first call with a given layout of
arguments runs it once on SX placeholders and keeps the result as a ``casadi.Function``;
later calls cost one function call, whose symbolic evaluation builds the helper's
operations on the actual operands in C++, with CasADi's usual simplifications. Each trace is
also stored in the on-disk cache (``trace-*.casadi``, named by lgpforce's source digest, the
CasADi version, the helper and the layout), so a later process reads it (about 0.3 ms)
instead of tracing again (about 1 ms).

The *layout* is, per argument: an SX that is not all constants is an input, keyed by its
sparsity; anything else is baked into the trace as the helper would have used it, keyed by
value (numbers, tuples, ``None``, numpy arrays, DMs and all-constant SX, an object's
``trace_key``). Calls without a symbolic SX argument, with keyword arguments or with an
argument that has no value to key it by run the helper itself (numbers in, numbers out). A
helper may return one expression or a tuple of them; one whose result reads symbols other
than its arguments, or that fails on placeholders, is not traced (it runs directly).

What a trace cannot reproduce is a simplification CasADi makes while building because an
operand is a constant: an input that mixes constants with expressions arrives as a
placeholder, so the trace may keep an operation that building directly would fold or
rewrite (the same values, another graph). The traced helpers are those for which the
whole compiled programs come out the same, operation for operation: ``tests/test_tracing.py``
compiles representative skeletons with tracing on and off (:data:`ENABLED`) and compares
the serialised functions, so the derivatives, the compiled libraries' digests and every
iterate stay what they were. (A :class:`lgpforce.nlp.Load`'s signed sum of wrenches is not
traced for this reason: its terms mix constant entries with expressions.)
"""

from __future__ import annotations

import functools
import pathlib
import re
from collections.abc import Callable
from typing import Any, TypeVar

import casadi as ca
import numpy as np

from lgpforce.cache import cache_file, source_unchanged, write_atomically

F = TypeVar("F", bound=Callable[..., Any])

#: Traced functions kept per helper: layouts beyond this (e.g. ever new numpy constants) run
#: the helper directly rather than grow the cache without bound.
MAX_LAYOUTS = 256
#: Off: every helper runs directly (the tests compare the two).
ENABLED = True
_UNTRACED = object()
#: Whether lgpforce's source files are still those this process imported (checked once,
#: before the first trace is stored).
_SOURCE_UNCHANGED: bool | None = None


def _static_key(value: Any) -> Any:
    """A hashable stand-in for an argument baked into the trace: numeric matrices and arrays
    by their values; an object with a ``trace_key`` (e.g. a grasp family) by that key."""
    if isinstance(value, ca.SX | ca.DM):  # an SX of constants only, or a DM
        m = ca.evalf(value) if isinstance(value, ca.SX) else value
        return (type(value).__name__, _pattern(m), np.asarray(m.nonzeros(), float).tobytes())
    if isinstance(value, np.ndarray):
        return ("ndarray", value.dtype.str, value.shape, value.tobytes())
    if isinstance(value, float):  # -0.0 and 0.0 apart (they are equal as keys)
        return ("float", value.hex())
    if isinstance(value, list | tuple):
        return (type(value).__name__, tuple(_static_key(v) for v in value))
    key = getattr(value, "trace_key", None)
    if key is not None:
        return (type(value).__name__, key)
    hash(value)  # a TypeError here means the helper takes an argument it cannot key
    return value


def _is_input(value: Any) -> bool:
    """An SX argument that is not all constants: a placeholder in the trace."""
    return isinstance(value, ca.SX) and not value.is_constant()


def _pattern(m: ca.SX | ca.DM) -> tuple:
    """A matrix's sparsity pattern as a key: its shape, and where it is not dense its
    column starts and rows."""
    rows, cols = m.shape
    if m.nnz() == rows * cols:  # dense: the shape says it all
        return (rows, cols)
    sp = m.sparsity()
    return (rows, cols, tuple(sp.colind()), tuple(sp.row()))


def traced(fn: F) -> F:
    """``fn`` evaluated, for symbolic SX arguments, through a function traced once per
    layout."""
    cache: dict[tuple, tuple[ca.Function, bool] | None] = {}

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        inputs = [_is_input(a) for a in args]
        if not ENABLED or kwargs or not any(inputs):  # (keywords: the helper itself)
            return fn(*args, **kwargs)
        try:
            key = tuple(_pattern(a) if given else _static_key(a)
                        for a, given in zip(args, inputs, strict=True))
        except TypeError:  # an argument with no value to key it by: the helper itself
            return fn(*args)
        entry = cache.get(key, _UNTRACED)
        if entry is _UNTRACED:
            if len(cache) >= MAX_LAYOUTS:
                return fn(*args)
            stored = _stored(fn, key)
            entry = _load(stored)
            if entry is None:
                entry = _trace(fn, args, inputs)
                _save(stored, entry)
            cache[key] = entry
        if entry is None:
            return fn(*args)
        function, several = entry
        out = function(*[a for a, given in zip(args, inputs, strict=True) if given])
        if not several:
            return out
        return tuple(out) if isinstance(out, list | tuple) else (out,)

    wrapper.traces = cache  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]


def stored(key: tuple, build: Callable[[], ca.Function]) -> ca.Function:
    """The function ``build()`` makes, read from the on-disk cache where an earlier process
    stored it under ``key`` (everything it depends on; lgpforce's source and CasADi's
    version name it too): the same function, whose symbolic calls build the same
    operations, for about a tenth of its building (the arms' kinematics functions,
    :class:`lgpforce.kinematics.ArmKinematics`). Built directly while tracing is off."""
    if not ENABLED:
        return build()
    import lgpforce

    path = cache_file("function", repr((lgpforce.SOURCE_DIGEST, ca.__version__, key)),
                      ".casadi")
    entry = _load(path)
    if entry is not None:
        return entry[0]
    function = build()
    _save(path, (function, False))
    return function


def _stored(fn: Callable[..., Any], key: tuple) -> pathlib.Path | None:
    """Where the on-disk cache keeps ``fn``'s trace for ``key``: named by lgpforce's source
    as this process imported it and the CasADi version too, so changed code is a miss."""
    import lgpforce

    return cache_file("trace", repr((lgpforce.SOURCE_DIGEST, ca.__version__, fn.__module__,
                                     fn.__qualname__, key)), ".casadi")


def _load(path: pathlib.Path | None) -> tuple[ca.Function, bool] | None:
    """A stored trace (None if there is none, or it does not read back)."""
    if path is None:
        return None
    try:
        data = path.read_bytes()
        several, _, text = data.partition(b"\n")
        return ca.Function.deserialize(text.decode()), several == b"tuple"
    except (OSError, RuntimeError, UnicodeDecodeError):
        return None


def _save(path: pathlib.Path | None, entry: tuple[ca.Function, bool] | None) -> None:
    """Store a new trace, unless lgpforce's source files changed since this process imported
    them (its helpers may not be what the files now say)."""
    global _SOURCE_UNCHANGED
    if path is None or entry is None:
        return
    if _SOURCE_UNCHANGED is None:
        _SOURCE_UNCHANGED = source_unchanged()
    if _SOURCE_UNCHANGED:
        function, several = entry
        write_atomically(path, (b"tuple" if several else b"one") + b"\n"
                         + function.serialize().encode())


def _name(fn: Callable[..., Any]) -> str:
    """A valid CasADi function name for ``fn``'s traces (no leading or repeated underscores)."""
    return "traced_" + re.sub("_+", "_", fn.__name__).strip("_")


def _trace(fn: Callable[..., Any], args: tuple, inputs: list[bool]
           ) -> tuple[ca.Function, bool] | None:
    """The function of ``fn`` at this layout (the symbolic arguments replaced by
    placeholders of their sparsity, the others as given), and whether it returns a tuple;
    None when ``fn``'s result is not a function of those arguments alone (it reads other
    symbols) or the helper does not take placeholders."""
    placeholders = [ca.SX.sym(f"a{i}", a.sparsity()) if given else a
                    for i, (a, given) in enumerate(zip(args, inputs, strict=True))]
    try:  # a helper that cannot take placeholders (it reads their values) runs directly
        out = fn(*placeholders)
        several = isinstance(out, tuple)
        outputs = [ca.SX(o) for o in (out if several else (out,))]
        symbols = [p for p, given in zip(placeholders, inputs, strict=True) if given]
        # (free symbols: the helper closes over expressions of its own)
        return ca.Function(_name(fn), symbols, outputs), several
    except (RuntimeError, TypeError, ValueError, NotImplementedError):
        return None
