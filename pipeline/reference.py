"""Reference motion of the whip from a model independent of the fitted PRBM.

The reference is a Cosserat rod integrated with PyElastica (optional extra
``reference``): the whip's length, radius, mass and Young's modulus from
:class:`~pipeline.config.WhipSpec`, shear modulus E/3 (incompressible), the
base node pinned in position with its rotation free (a frictionless pivot),
gravity along -y, released straight, horizontal and at rest at t = 0.

Optional damping uses PyElastica's ``AnalyticalLinearDamper`` with a
``uniform_damping_constant`` (1/s) applied to the translational and angular
velocities of every element: it is drag-like, so unlike the PRBM's joint
damping it also slows the rigid swing. Default 0 (undamped).

Without PyElastica the fallback is a PRBM of order 99 at K_theta = 1,
undamped, which the simulator tests show is converged in N to well under
1 % L; the record says which source produced it.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.config import SimulationParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.prbm import build_model
from pipeline.records import default_station_s_m, frozen_array
from pipeline.simulate import simulate

SOURCE_ROD = "pyelastica-cosserat-rod"
SOURCE_PRBM = "prbm-N99-K_theta-1-undamped"
FALLBACK_ORDER = 99


class ReferenceError(PipelineError):
    """The reference motion could not be computed."""


@dataclass(frozen=True)
class ReferenceParams:
    """How to compute the reference motion.

    Attributes
    ----------
    duration_s : float
        Simulated time after release.
    output_rate_hz : float
        Rate at which the centreline is recorded (>= 2 kHz so renders can
        integrate motion blur).
    elements : int
        Rod elements (nodes = elements + 1).
    max_time_step_s : float
        Upper bound on the symplectic time step; the step used divides the
        output interval exactly.
    damping_per_s : float
        ``uniform_damping_constant`` of PyElastica's AnalyticalLinearDamper.
    backend : str
        "pyelastica", "prbm", or "auto" (PyElastica when installed).
    """

    duration_s: float = 1.2
    output_rate_hz: float = 4800.0
    elements: int = 100
    max_time_step_s: float = 2e-5
    damping_per_s: float = 0.0
    backend: str = "auto"

    def __post_init__(self) -> None:
        if not (self.duration_s > 0 and self.output_rate_hz >= 100 and self.elements >= 4):
            raise ReferenceError(
                "reference: expected duration_s > 0, output_rate_hz >= 100 and elements >= 4, "
                f"got {self.duration_s}, {self.output_rate_hz}, {self.elements}"
            )
        if self.backend not in ("auto", "pyelastica", "prbm"):
            raise ReferenceError(
                f"reference backend: expected auto, pyelastica or prbm, got {self.backend!r}"
            )


@dataclass(frozen=True)
class ReferenceMotion:
    """Centreline of the whip over time.

    Attributes
    ----------
    t_s : (T,) float64
        Seconds from release.
    nodes_m : (T, M, 2) float64
        World positions (pivot at origin, y up) of M centreline nodes at
        rest arc lengths ``node_s_m``.
    node_s_m : (M,) float64
        Rest arc length of each node, 0 .. L.
    source : str
        Which model produced it (``SOURCE_ROD`` or ``SOURCE_PRBM``).
    energy_j : (T,) float64
        Total mechanical energy (kinetic + elastic + gravitational, zero of
        potential at the pivot height); NaN where the source does not give it.
    """

    t_s: np.ndarray
    nodes_m: np.ndarray
    node_s_m: np.ndarray
    source: str
    energy_j: np.ndarray

    def __post_init__(self) -> None:
        t_s = frozen_array("t_s", self.t_s, (None,))
        node_s_m = frozen_array("node_s_m", self.node_s_m, (None,))
        object.__setattr__(self, "t_s", t_s)
        object.__setattr__(self, "node_s_m", node_s_m)
        object.__setattr__(
            self, "nodes_m", frozen_array("nodes_m", self.nodes_m, (t_s.size, node_s_m.size, 2))
        )
        object.__setattr__(
            self, "energy_j", frozen_array("energy_j", self.energy_j, (t_s.size,), allow_nan=True)
        )


def reference_key(spec: WhipSpec, params: ReferenceParams, backend: str) -> str:
    """Content key of a reference computation (for the runner's cache), 16 hex digits."""
    text = json.dumps({"spec": asdict(spec), "params": asdict(params), "backend": backend}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def pyelastica_available() -> bool:
    """Whether the optional ``reference`` extra (PyElastica) is installed."""
    try:
        import elastica  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_backend(params: ReferenceParams) -> str:
    """The backend ``params`` asks for, with "auto" resolved; error if unavailable."""
    if params.backend == "prbm":
        return "prbm"
    if pyelastica_available():
        return "pyelastica"
    if params.backend == "pyelastica":
        raise ReferenceError('PyElastica is not installed; install it with pip install ".[reference]"')
    return "prbm"


def compute_reference(spec: WhipSpec, params: ReferenceParams) -> ReferenceMotion:
    """Integrate the reference motion from a horizontal release at rest.

    Parameters
    ----------
    spec : WhipSpec
    params : ReferenceParams

    Returns
    -------
    ReferenceMotion
    """
    if resolve_backend(params) == "pyelastica":
        return _rod_motion(spec, params)
    return _prbm_motion(spec, params)


def stations_from_nodes(motion: ReferenceMotion, station_s_m: np.ndarray | None = None) -> np.ndarray:
    """Positions at arc lengths ``station_s_m`` by linear interpolation between nodes.

    Returns
    -------
    (T, S, 2) float64, metres
    """
    s_m = default_station_s_m(float(motion.node_s_m[-1])) if station_s_m is None else station_s_m
    index = np.clip(np.searchsorted(motion.node_s_m, s_m, side="right") - 1, 0, motion.node_s_m.size - 2)
    weight = (s_m - motion.node_s_m[index]) / (motion.node_s_m[index + 1] - motion.node_s_m[index])
    nodes = motion.nodes_m
    return nodes[:, index] * (1.0 - weight)[None, :, None] + nodes[:, index + 1] * weight[None, :, None]


def _rod_motion(spec: WhipSpec, params: ReferenceParams) -> ReferenceMotion:
    import elastica as ea

    steps_per_output = math.ceil(1.0 / (params.output_rate_hz * params.max_time_step_s))
    dt_s = 1.0 / (params.output_rate_hz * steps_per_output)
    total_steps = round(params.duration_s / dt_s)
    density = spec.mass_kg / (math.pi * spec.radius_m**2 * spec.length_m)

    class Simulator(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping, ea.CallBacks):
        pass

    simulator = Simulator()
    rod = ea.CosseratRod.straight_rod(
        params.elements,
        np.zeros(3),
        np.array([1.0, 0.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
        spec.length_m,
        spec.radius_m,
        density,
        youngs_modulus=spec.youngs_modulus_pa,
        shear_modulus=spec.youngs_modulus_pa / 3.0,
    )
    simulator.append(rod)
    # Pin the base node in position only: its director (rotation) stays free.
    simulator.constrain(rod).using(ea.GeneralConstraint, constrained_position_idx=(0,))
    simulator.add_forcing_to(rod).using(
        ea.GravityForces, acc_gravity=np.array([0.0, -spec.gravity_m_s2, 0.0])
    )
    if params.damping_per_s > 0:
        simulator.dampen(rod).using(
            ea.AnalyticalLinearDamper, uniform_damping_constant=params.damping_per_s, time_step=dt_s
        )
    recorded: dict[str, list] = {"t": [], "xy": [], "energy": []}

    class Recorder(ea.CallBackBaseClass):
        def make_callback(self, system, time, current_step: int) -> None:
            if current_step % steps_per_output:
                return
            recorded["t"].append(float(time))
            recorded["xy"].append(system.position_collection[:2].T.copy())
            recorded["energy"].append(_rod_energy(system, spec.gravity_m_s2))

    simulator.collect_diagnostics(rod).using(Recorder)
    simulator.finalize()
    with contextlib.redirect_stdout(io.StringIO()):  # PyElastica prints its final time
        ea.integrate(ea.PositionVerlet(), simulator, params.duration_s, total_steps, progress_bar=False)
    node_s_m = np.linspace(0.0, spec.length_m, params.elements + 1)
    return ReferenceMotion(
        t_s=np.array(recorded["t"]),
        nodes_m=np.array(recorded["xy"]),
        node_s_m=node_s_m,
        source=SOURCE_ROD,
        energy_j=np.array(recorded["energy"]),
    )


def _rod_energy(rod, gravity_m_s2: float) -> float:
    """Kinetic + elastic + gravitational energy of a PyElastica rod, joules."""
    potential = float(np.sum(rod.mass * gravity_m_s2 * rod.position_collection[1]))
    return float(
        rod.compute_translational_energy()
        + rod.compute_rotational_energy()
        + rod.compute_bending_energy()
        + rod.compute_shear_energy()
        + potential
    )


def _prbm_motion(spec: WhipSpec, params: ReferenceParams) -> ReferenceMotion:
    node_s_m = np.linspace(0.0, spec.length_m, params.elements + 1)
    model = build_model(spec, FALLBACK_ORDER, damping="off", station_s_m=node_s_m)
    count = round(params.duration_s * params.output_rate_hz) + 1
    t_s = np.arange(count) / params.output_rate_hz
    result = simulate(
        model,
        1.0,
        t_s,
        params=SimulationParams(damping="off"),
    )
    return ReferenceMotion(
        t_s=t_s,
        nodes_m=result.stations_m,
        node_s_m=node_s_m,
        source=SOURCE_PRBM,
        energy_j=np.full(count, np.nan),
    )


def motion_to_arrays(motion: ReferenceMotion) -> dict[str, np.ndarray]:
    """Arrays for ``numpy.savez`` (the runner's cache format)."""
    return {
        "t_s": motion.t_s,
        "nodes_m": motion.nodes_m,
        "node_s_m": motion.node_s_m,
        "energy_j": motion.energy_j,
        "source": np.array(motion.source),
    }


def motion_from_arrays(arrays) -> ReferenceMotion:
    """Inverse of :func:`motion_to_arrays`."""
    try:
        return ReferenceMotion(
            t_s=arrays["t_s"],
            nodes_m=arrays["nodes_m"],
            node_s_m=arrays["node_s_m"],
            source=str(arrays["source"]),
            energy_j=arrays["energy_j"],
        )
    except KeyError as missing:
        raise ReferenceError(f"reference file lacks the array {missing}; delete it to recompute") from None
