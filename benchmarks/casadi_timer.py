"""What CasADi's per-call timer costs a SUNDIALS integrator (``bench_simulate.py --timer-cost``).

CasADi 3.8 times every call an integrator makes to its right-hand side or
Jacobian (``OracleFunction::calc_function`` reads ``std::clock()`` before and
after the call), whatever ``record_time`` or ``print_time`` say. ``clock()``
reads the process's CPU time, which Linux serves by a system call (no vDSO
shortcut for CPU-time clocks), so what a call costs depends on the machine:
about 1 us in this project's virtual machines, next to 0.8 us for the 19R
right-hand side itself. Three measurements make that visible:

* :func:`clock_call_s`: the cost of one ``clock()`` in this process;
* :func:`timed_oracle_calls`: how many timed calls one integration makes;
* :func:`clock_stub`: a shared library whose ``clock()`` returns 0, for
  ``LD_PRELOAD`` in a child process: the same runs with the timer's system
  calls gone (a measurement, never a setting of the project).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

CLOCK_READS_PER_CALL = 2
"""``clock()`` reads per timed call: one when the timer starts, one when it stops."""

_CLOCK_LOOP_CALLS = 200_000  # enough for the loop's mean to settle to a few nanoseconds
_INTEGRATOR_CLASSES = ("CvodesInterface", "IdasInterface")
_STUB_SOURCE = "#include <time.h>\nclock_t clock(void) { return 0; }\n"


def clock_call_s() -> float:
    """Seconds one ``clock()`` costs in this process, ctypes' own call overhead subtracted.

    The overhead is measured by a libc function that does no system call (``labs``) in the same loop;
    the fastest of three loops of each is kept (the machine's noise only adds time). Symbols are looked
    up as CasADi's are, in the process's global scope, so under :func:`clock_stub`'s ``LD_PRELOAD`` this
    measures the stub.
    """
    process = ctypes.CDLL(None)
    clock, labs = process.clock, process.labs

    def per_call_s(function: Callable[..., int]) -> float:
        best = float("inf")
        for _ in range(3):
            started = time.perf_counter()
            for _ in range(_CLOCK_LOOP_CALLS):
                function(0) if function is labs else function()
            best = min(best, (time.perf_counter() - started) / _CLOCK_LOOP_CALLS)
        return best

    return max(per_call_s(clock) - per_call_s(labs), 0.0)


def timed_calls_of(integrator: ca.Function) -> int:
    """Timed oracle calls (right-hand sides, Jacobians, ...) of ``integrator``'s last evaluation."""
    return int(sum(value for key, value in integrator.stats().items() if key.startswith("n_call_")))


def timed_oracle_calls(function: ca.Function, x0: np.ndarray, p: np.ndarray) -> int | None:
    """Timed oracle calls one evaluation of ``function`` makes, or None if that cannot be counted.

    ``function`` must run exactly one CVODES integration: the integrator itself, or an MX Function
    around it (the project's simulators are), in which case that integrator is found and evaluated on
    its own with ``x0`` and ``p``, which must then be its inputs too (true of the straight start at
    rest, all zeros in relative and absolute angles). A wrapper holding no CVODES integrator or several
    SUNDIALS ones gives None; one that chooses between the integrator and a method without oracle calls
    (the SDIRK) would be miscounted, so the benchmark counts only methods that are one CVODES run.
    """
    if function.class_name() == "CvodesInterface":
        integrator = function
    else:
        inner = [f for f in function.find_functions() if f.class_name() in _INTEGRATOR_CLASSES]
        if len(inner) != 1 or inner[0].class_name() != "CvodesInterface":
            return None
        integrator = inner[0]
        integrator(x0=x0, p=p)
    return timed_calls_of(integrator)


def clock_stub(directory: Path) -> Path | None:
    """Compile the ``clock()``-returns-0 library into ``directory``; None without a C compiler."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None or not sys.platform.startswith("linux"):
        return None
    source, library = directory / "clock_stub.c", directory / "libclock_stub.so"
    source.write_text(_STUB_SOURCE)
    subprocess.run([compiler, "-shared", "-fPIC", "-O1", str(source), "-o", str(library)], check=True)
    return library
