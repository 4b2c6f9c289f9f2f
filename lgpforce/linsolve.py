"""Ipopt's linear solver: lgpforce's own factorisation of its small KKT systems.

Every Ipopt iteration solves the augmented (KKT) system once or more, and on these programs
(tens of variables, hundreds of inequality rows) MUMPS, the solver CasADi's Ipopt ships,
spends most of an iteration on it: a nut program's 977-row system took about 2 ms a
factorisation. ``kkt.c`` eliminates the inequalities' slacks and multipliers with threshold
pivots and factorises the remaining rows densely (LAPACK's Bunch-Kaufman, from the BLAS
CasADi ships), behind the interface of HSL's MA27, which Ipopt loads from any library named
by its ``hsllib`` option. :func:`library` compiles it once per machine into the cache
(``kkt-<digest>.so``, :mod:`lgpforce.native`); :func:`ipopt_options` are the options that
select it, given to the keyframe programs, the stability bound's closures and the path
program alike.

``LGPFORCE_LINEAR_SOLVER=mumps`` keeps MUMPS (as does a machine without a C compiler or
without CasADi's bundled BLAS, with a warning): the same programs, other rounding, so the
nonconvex nut programs can end at other local optima (docs/benchmarks.md).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

from lgpforce import native

#: The C source of the solver.
SOURCE = Path(__file__).with_name("kkt.c")
#: Compiler flags (no fast-math: IEEE arithmetic as written).
FLAGS = ("-O2", "-fPIC", "-shared")
#: The pivot threshold u of the sparse eliminations (Ipopt's ``ma27_pivtol``), and the
#: largest Ipopt may raise it to when a solve is not accurate enough (``ma27_pivtolmax``).
PIVTOL, PIVTOLMAX = 1e-4, 0.1
#: CasADi's bundled OpenBLAS, which provides LAPACK's dsytrf/dsytrs.
BLAS_NAME = "libcasadi-tp-openblas.so.0"

_LIBRARY: list[Path | None] = []  # memo: [] until resolved


def choice() -> str:
    """``"mumps"`` when ``LGPFORCE_LINEAR_SOLVER`` asks for it, else ``"kkt"``."""
    value = os.environ.get("LGPFORCE_LINEAR_SOLVER", "kkt").strip().lower()
    if value not in ("kkt", "mumps"):
        raise ValueError(f"LGPFORCE_LINEAR_SOLVER={value!r}: expected 'kkt' or 'mumps'")
    return value


def _blas() -> Path | None:
    import casadi

    found = Path(casadi.__file__).parent / BLAS_NAME
    return found if found.exists() else None


def library() -> Path | None:
    """The compiled solver (built on first use, then read from the cache), or None when
    MUMPS is to be used: asked for, or the library cannot be built here."""
    if _LIBRARY:
        return _LIBRARY[0]
    found = None if choice() == "mumps" else _build()
    _LIBRARY.append(found)
    return found


def _build() -> Path | None:
    blas = _blas()
    if blas is None:
        warnings.warn(f"lgpforce's KKT solver needs CasADi's bundled BLAS (no {BLAS_NAME}): "
                      "Ipopt uses MUMPS", RuntimeWarning, stacklevel=3)
        return None
    try:
        return native.build("kkt", SOURCE, FLAGS, (f"-L{blas.parent}", f"-l:{BLAS_NAME}",
                                                  f"-Wl,-rpath,{blas.parent}", "-lm"))
    except native.NativeBuildError as error:
        warnings.warn(f"lgpforce's KKT solver could not be built ({error}): Ipopt uses MUMPS",
                      RuntimeWarning, stacklevel=3)
        return None


def ipopt_options() -> dict[str, Any]:
    """Ipopt's options that select the solver (none: MUMPS, Ipopt's default)."""
    found = library()
    if found is None:
        return {}
    return {"linear_solver": "ma27", "hsllib": str(found), "linear_system_scaling": "none",
            "ma27_pivtol": PIVTOL, "ma27_pivtolmax": PIVTOLMAX}


def name() -> str:
    """The linear solver Ipopt uses in this process, as reports name it."""
    return "lgpforce kkt" if library() is not None else "mumps"
