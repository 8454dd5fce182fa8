"""The measurements behind ``bench_simulate.py --timer-cost`` (benchmarks/casadi_timer.py).

The benchmark's claim that CasADi's per-call timer costs a short chain's run
so much rests on two counts and a stub; each is checked here against
something it does not compute itself: CVODES' own counters, and what
``clock()`` returns in a child process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.casadi_timer import clock_stub, timed_calls_of, timed_oracle_calls
from pipeline.config import SimulationParams, WhipSpec
from pipeline.prbm import build_model
from pipeline.simulate import make_simulator, parameter_vector
from tests.casadi_prbm import CasadiPrbm

ORDER = 4  # small: the counts, not the speed, are under test
TIMES_S = np.linspace(0.0, 0.5, 51)


def cvodes_counted_calls(stats: dict) -> int:
    """Right-hand sides plus Jacobians by CVODES' own counters (each Newton-matrix setup asks for one)."""
    return int(stats["nfevals"] + stats["nlinsetups"])


@pytest.mark.parametrize(("damping", "method"), [("off", "adams"), ("consistent", "bdf-ode")])
def test_the_calls_of_a_wrapped_integrator_are_those_cvodes_counts(damping: str, method: str) -> None:
    model = build_model(WhipSpec(), ORDER, damping=damping)
    simulator = make_simulator(model, TIMES_S, SimulationParams(), method=method)
    p = parameter_vector(0.3, 0.0 if damping == "off" else 1.0)
    x0 = np.zeros(2 * model.n_links)

    calls = timed_oracle_calls(simulator.integrator, x0, p)

    inner = [f for f in simulator.integrator.find_functions() if f.class_name() == "CvodesInterface"]
    assert calls is not None and calls > 0
    assert calls == cvodes_counted_calls(inner[0].stats())


def test_the_independent_integrators_calls_are_those_cvodes_counts() -> None:
    independent = CasadiPrbm(ORDER, damping="eq12").integrator(TIMES_S, rtol=1e-6, atol=1e-6)
    independent(x0=np.zeros(2 * (ORDER + 1)), p=[0.0, 1.0])
    assert timed_calls_of(independent) == cvodes_counted_calls(independent.stats())
    assert timed_oracle_calls(independent, np.zeros(2 * (ORDER + 1)), np.array([0.0, 1.0])) > 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="LD_PRELOAD is Linux's")
def test_the_stub_makes_clock_return_zero_in_a_child_process(tmp_path: Path) -> None:
    stub = clock_stub(tmp_path)
    assert stub is not None  # the project's own compiled models need the same C compiler
    probe = "import ctypes, time; [sum(range(10**5)) for _ in range(20)]; print(ctypes.CDLL(None).clock())"
    unstubbed = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    stubbed = subprocess.run(
        [sys.executable, "-c", probe],
        capture_output=True,
        text=True,
        check=True,
        env=os.environ | {"LD_PRELOAD": str(stub)},
    )
    assert int(unstubbed.stdout) > 0  # the busy loop above took some CPU time
    assert int(stubbed.stdout) == 0
