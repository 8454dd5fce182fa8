"""Reference rod benchmark: the Kelvin-Voigt forcing's cost and its single-mode accuracy, before and after.

"before" is the forcing that took the damping couple at the rates a step would end with under that couple
alone (``legacy_kelvin_voigt_class`` below, kept as it was); "after" is ``pipeline.reference``'s, whose
backward-Euler balance also holds the rod's own (elastic, shear) and external couples. Both run in the same
process, their repeats interleaved, beside the undamped rod.

* Speed: wall time per simulated second of the whip (Tab. 1) released from horizontal, at the default
  100 elements and 2e-5 s steps and at 10 elements and 5e-5 s; the fastest of ``--repeats`` runs, and the
  spread (slowest - fastest) / fastest as the machine's noise.
* Accuracy (``--accuracy``): a 0.2 m cantilever of the whip's section without gravity, released from a
  small bend, its first mode's energy decay rate sigma (energy at the tip's zero crossings, exact for one
  damped mode) over tau omega^2 (omega from the crossings), at each element count and step.

Run from the repository root:

    python benchmarks/bench_reference.py [--repeats 3] [--accuracy]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pipeline.reference as reference
from pipeline.config import WhipSpec
from pipeline.reference import ReferenceParams, compute_reference

SIMULATED_S = 0.1
TAU_S = 30e-3  # the middle of the damped footage's relaxation times (tests: 25-40 ms)
MODE_TAU_S = 4.5e-3  # the cantilever's: its first mode lightly damped, its second dead within 0.1 s


@functools.cache
def legacy_kelvin_voigt_class() -> type:
    """The forcing as it was: backward Euler on the elements' rates under the damping couple alone."""
    from elastica.external_forces import NoForces
    from scipy.linalg import solve_banded

    class LegacyKelvinVoigtBending(NoForces):
        def __init__(self, relaxation_time_s: float, time_step_s: float, fixed_first: bool = False) -> None:
            super().__init__()
            self.relaxation_time_s = float(relaxation_time_s)
            self.time_step_s = float(time_step_s)
            self.fixed_first = bool(fixed_first)

        def apply_torques(self, system, time: float = 0.0) -> None:
            axis = system.director_collection[:, 2, :]
            rates = np.einsum("jk,jk->k", axis, system.omega_collection)
            inertia = np.einsum("jk,jjk,jk->k", axis, system.mass_second_moment_of_inertia, axis)
            effective = inertia / (self.time_step_s * system.dilatation)
            coupling = self.relaxation_time_s * system.bend_matrix[0, 0, :] / system.rest_voronoi_lengths
            banded = np.zeros((3, rates.size))
            banded[1] = effective + np.pad(coupling, (1, 0)) + np.pad(coupling, (0, 1))
            banded[0, 1:] = -coupling
            banded[2, :-1] = -coupling
            right = effective * rates
            if self.fixed_first:
                banded[1, 0], banded[0, 1], right[0] = 1.0, 0.0, rates[0]
            ended = solve_banded((1, 1), banded, right)
            couple = coupling * np.diff(ended)
            torque = np.pad(couple, (0, 1)) - np.pad(couple, (1, 0))
            if self.fixed_first:
                torque[0] = 0.0
            system.external_torques += axis * torque

    return LegacyKelvinVoigtBending


CURRENT = reference.kelvin_voigt_bending_class
VARIANTS: dict[str, Callable[[], type]] = {"before": legacy_kelvin_voigt_class, "after": CURRENT}


def run(variant: str, spec: WhipSpec, params: ReferenceParams):
    """compute_reference with the named forcing ("undamped": Kelvin-Voigt off); (motion, wall s)."""
    reference.kelvin_voigt_bending_class = VARIANTS.get(variant, CURRENT)  # type: ignore[assignment]
    start = time.perf_counter()
    motion = compute_reference(spec, params)
    return motion, time.perf_counter() - start


def speed_table(repeats: int) -> None:
    spec = WhipSpec()
    cases = [(100, 2e-5), (10, 5e-5)]
    tau_ms = TAU_S * 1e3
    print(f"\nwall s per simulated second ({SIMULATED_S} s simulated, best of {repeats}; tau {tau_ms:g} ms)")
    columns = ("undamped", "before", "after", "after/before", "spread")
    print(f"{'elements':>8} {'step s':>8} " + " ".join(f"{name:>12}" for name in columns))
    for elements, step_s in cases:
        times: dict[str, list[float]] = {"undamped": [], "before": [], "after": []}
        for _ in range(repeats):
            for variant in times:
                viscosity = 0.0 if variant == "undamped" else TAU_S * spec.youngs_modulus_pa
                params = ReferenceParams(
                    duration_s=SIMULATED_S,
                    output_rate_hz=500.0,
                    elements=elements,
                    max_time_step_s=step_s,
                    backend="pyelastica",
                    kelvin_voigt_pa_s=viscosity,
                )
                times[variant].append(run(variant, spec, params)[1] / SIMULATED_S)
        best = {name: min(values) for name, values in times.items()}
        spread = max((max(values) - min(values)) / min(values) for values in times.values())
        values = [best["undamped"], best["before"], best["after"], best["after"] / best["before"]]
        cells = " ".join(f"{value:>12.2f}" for value in values)
        print(f"{elements:>8} {step_s:>8.0e} {cells} {spread:>12.0%}")


def mode_ratio(variant: str, elements: int, step_s: float) -> float:
    """sigma / (tau omega^2) of the cantilever's first mode (module docstring)."""
    short = WhipSpec(length_m=0.2, mass_kg=0.03, gravity_m_s2=1e-9)
    params = ReferenceParams(
        duration_s=0.5,
        output_rate_hz=2000.0,
        elements=elements,
        max_time_step_s=step_s,
        backend="pyelastica",
        sag_m=0.002,
        base="driven",
        drive_amplitude_deg=0.0,
        kelvin_voigt_pa_s=MODE_TAU_S * short.youngs_modulus_pa,
    )
    motion, _ = run(variant, short, params)
    chord = motion.nodes_m[0, 1] - motion.nodes_m[0, 0]
    across = motion.nodes_m[:, -1] @ (np.array([-chord[1], chord[0]]) / np.linalg.norm(chord))
    i = np.nonzero(np.sign(across[:-1]) * np.sign(across[1:]) < 0)[0]
    part = across[i] / (across[i] - across[i + 1])
    t_s = motion.t_s[i] + part * (motion.t_s[i + 1] - motion.t_s[i])
    log_energy = np.log(motion.energy_j[i] * (1.0 - part) + motion.energy_j[i + 1] * part)
    late = t_s >= 0.1
    if late.sum() < 3 or not np.isfinite(log_energy[late]).all():
        return float("nan")  # too few crossings, or the rod blew up
    sigma = -np.polyfit(t_s[late], log_energy[late], 1)[0]
    omega2 = (np.pi / np.diff(t_s[late]).mean()) ** 2 + sigma**2 / 4
    return float(sigma / (MODE_TAU_S * omega2))


def accuracy_table() -> None:
    tau_ms = MODE_TAU_S * 1e3
    print(f"\nfirst mode's energy decay / (tau omega^2), 0.2 m cantilever, tau {tau_ms:g} ms (nan: unstable)")
    print(f"{'elements':>8} {'step s':>9} {'before':>8} {'after':>8}")
    for elements, step_s in [(10, 5e-5), (10, 2e-5), (10, 1.25e-5), (20, 5e-5), (20, 2e-5), (40, 2e-5)]:
        before, after = (mode_ratio(variant, elements, step_s) for variant in ("before", "after"))
        print(f"{elements:>8} {step_s:>9.2e} {before:>8.3f} {after:>8.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--accuracy", action="store_true", help="also the single-mode decay table")
    args = parser.parse_args()
    print("load average (1, 5, 15 min): " + ", ".join(f"{load:.2f}" for load in os.getloadavg()))
    speed_table(args.repeats)
    if args.accuracy:
        accuracy_table()
    print("load average (1, 5, 15 min): " + ", ".join(f"{load:.2f}" for load in os.getloadavg()))


if __name__ == "__main__":
    main()
