"""Reference motion of the whip from a model independent of the fitted PRBM.

The reference is a Cosserat rod integrated with PyElastica (optional extra
``reference``): the whip's length, radius, mass and Young's modulus from
:class:`~pipeline.config.WhipSpec`, shear modulus E/3 (incompressible), the
base node pinned in position, gravity along -y.

* **Start.** Released at rest at t = 0 from a shape turned ``release_angle_deg``
  about the pivot (0: horizontal, negative: below) and, with ``sag_m``, sagging:
  the small-deflection shape of a beam pinned at both ends under its own weight
  (a whip resting on a support at its tip), scaled so that its middle hangs
  ``sag_m`` below the chord, with tangent angle
  phi(s) = -16 sag / (5 L) (1 - 6 (s/L)^2 + 4 (s/L)^3). The rod's rest shape
  stays straight, so the sag is stressed, as a sagging whip is.
* **Base.** Free to rotate (a frictionless pivot), or ``base = "driven"``: the
  first element's director is turned to theta_b(t) = theta_b(0) +
  A (1 - cos 2 pi f t) / 2 (``drive_amplitude_deg``, ``drive_frequency_hz``; it
  starts from rest), a motor's clamp. :func:`base_angle_rad` gives theta_b.
  The clamped element is centred on the pivot (its nodes at -l/2 and l/2, the
  whip's arc length s = 0 at its middle), so the rod's first bending couple,
  at s = l / 2, stands for the material of 0 .. l, and the rod bends from the
  clamp on: a clamped element that started at the pivot would hold the
  whip's first l rigid where a clamp's moment is largest, a rod stiffer by
  O(l / L) (its first half element lost). The recorded node 0 is the pivot.
* **Damping.** ``kelvin_voigt_pa_s`` adds Kelvin-Voigt bending damping: the
  material's bending moment is E I kappa + eta I kappa_dot, applied as a couple
  eta I (omega_{i+1} - omega_i) / l_i against the rate of change of curvature
  between neighbouring elements (exact for planar motion), by the custom
  forcing :class:`KelvinVoigtBending`, backward Euler over each step with the
  rod's own couples in the balance, so a bending mode decays at tau omega^2
  whatever the step. Its relaxation time eta / E is the PRBM's Kelvin-Voigt
  beta (a joint of length gamma L then has c / K = beta).
  Optional drag-like damping uses PyElastica's ``AnalyticalLinearDamper``
  with a ``uniform_damping_constant`` (1/s) on every element's translational
  and angular velocities; unlike the PRBM's joint damping it also slows the
  rigid swing. Both default to 0 (undamped).

Without PyElastica the fallback is a PRBM of order 99 at K_theta = 1 (with
the same start, base drive and Kelvin-Voigt damping), which the simulator
tests show is converged in N to well under 1 % L; the record says which
source produced it.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from pipeline.config import KELVIN_VOIGT_UNIT_S, SimulationParams, WhipSpec
from pipeline.errors import PipelineError
from pipeline.prbm import build_model, whip_links
from pipeline.records import BaseDrive, InitialState, default_station_s_m, frozen_array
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
    release_angle_deg : float
        The start turned about the pivot, degrees (negative: below horizontal).
    sag_m : float
        Sag of the starting shape at its middle, metres (module docstring).
    base : {"free", "driven"}
        A free pivot, or a base element turned by a motor (module docstring).
    drive_amplitude_deg, drive_frequency_hz : float
        The driven base's swing A, degrees (negative: clockwise, downwards), and its frequency f.
    kelvin_voigt_pa_s : float
        Kelvin-Voigt bending viscosity eta of the material, Pa s (relaxation time eta / E).
    """

    duration_s: float = 1.2
    output_rate_hz: float = 4800.0
    elements: int = 100
    max_time_step_s: float = 2e-5
    damping_per_s: float = 0.0
    backend: str = "auto"
    release_angle_deg: float = 0.0
    sag_m: float = 0.0
    base: str = "free"
    drive_amplitude_deg: float = 0.0
    drive_frequency_hz: float = 1.0
    kelvin_voigt_pa_s: float = 0.0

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
        if self.base not in ("free", "driven"):
            raise ReferenceError(f"reference base: expected free or driven, got {self.base!r}")
        if not (abs(self.release_angle_deg) < 90 and self.sag_m >= 0 and self.kelvin_voigt_pa_s >= 0):
            raise ReferenceError(
                "reference: expected |release_angle_deg| < 90, sag_m >= 0 and kelvin_voigt_pa_s >= 0, got "
                f"{self.release_angle_deg}, {self.sag_m}, {self.kelvin_voigt_pa_s}"
            )
        if not self.drive_frequency_hz > 0:
            raise ReferenceError(f"reference drive_frequency_hz: expected > 0, got {self.drive_frequency_hz}")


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


# Options added after the first references were cached: they enter the key only when set, so the
# keys (and cached files) of references that do not use them stay as they were.
_LATER_OPTIONS = (
    "release_angle_deg",
    "sag_m",
    "base",
    "drive_amplitude_deg",
    "drive_frequency_hz",
    "kelvin_voigt_pa_s",
)


def reference_key(spec: WhipSpec, params: ReferenceParams, backend: str) -> str:
    """Content key of a reference computation (for the runner's cache), 16 hex digits."""
    options = asdict(params)
    defaults = asdict(ReferenceParams())
    for name in _LATER_OPTIONS:
        if options[name] == defaults[name]:
            del options[name]
    if params.base == "free":
        options.pop("drive_amplitude_deg", None)
        options.pop("drive_frequency_hz", None)
    else:
        options["clamp"] = "centred"  # the clamped element centred on the pivot (module docstring)
    if params.kelvin_voigt_pa_s > 0:
        # The forcing's balance holds the rod's own couples: a damped rod cached without them (its modes
        # damped 6-25 % weakly) is not this one.
        options["kelvin_voigt_balance"] = "all-couples"
    text = json.dumps({"spec": asdict(spec), "params": options, "backend": backend}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def start_angles_rad(spec: WhipSpec, params: ReferenceParams, s_m: np.ndarray) -> np.ndarray:
    """Tangent angle of the starting shape at arc lengths ``s_m`` (module docstring), radians."""
    u = np.asarray(s_m, float) / spec.length_m
    bend = -16.0 * params.sag_m / (5.0 * spec.length_m) * (1.0 - 6.0 * u**2 + 4.0 * u**3)
    return math.radians(params.release_angle_deg) + bend


def base_angle_rad(spec: WhipSpec, params: ReferenceParams, t_s: np.ndarray) -> np.ndarray:
    """The base's angle over time: the start's tangent at the pivot, plus the drive's swing if driven."""
    start = float(start_angles_rad(spec, params, np.zeros(1))[0])
    t = np.maximum(np.asarray(t_s, float), 0.0)
    if params.base != "driven":
        return np.full(t.shape, start)
    swing = (
        math.radians(params.drive_amplitude_deg)
        * 0.5
        * (1.0 - np.cos(2 * math.pi * params.drive_frequency_hz * t))
    )
    return start + swing


def base_rate_rad_s(params: ReferenceParams, t_s: float) -> float:
    """d theta_b / dt of the driven base (0 for a free one)."""
    if params.base != "driven":
        return 0.0
    omega = 2 * math.pi * params.drive_frequency_hz
    return math.radians(params.drive_amplitude_deg) * 0.5 * omega * math.sin(omega * max(t_s, 0.0))


def reference_drive(spec: WhipSpec, params: ReferenceParams) -> BaseDrive:
    """The driven base's angle as a :class:`~pipeline.records.BaseDrive`, sampled at 2 kHz."""
    t_s = np.arange(0.0, params.duration_s + 1e-3, 5e-4)
    return BaseDrive(t_s, base_angle_rad(spec, params, t_s), "reference")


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
    position, directors = _start_geometry(spec, params)
    rod = ea.CosseratRod.straight_rod(
        params.elements,
        position[:, 0].copy(),
        np.array([1.0, 0.0, 0.0]),
        np.array([0.0, 0.0, 1.0]),
        spec.length_m,
        spec.radius_m,
        density,
        youngs_modulus=spec.youngs_modulus_pa,
        shear_modulus=spec.youngs_modulus_pa / 3.0,
        position=position,
        directors=directors,
    )
    simulator.append(rod)
    if params.base == "driven":
        simulator.constrain(rod).using(
            driven_base_class(),
            params=params,
            spec=spec,
            constrained_position_idx=(0, 1),
            constrained_director_idx=(0,),
        )
    else:
        # Pin the base node in position only: its director (rotation) stays free.
        simulator.constrain(rod).using(ea.GeneralConstraint, constrained_position_idx=(0,))
    simulator.add_forcing_to(rod).using(
        ea.GravityForces, acc_gravity=np.array([0.0, -spec.gravity_m_s2, 0.0])
    )
    if params.kelvin_voigt_pa_s > 0:
        simulator.add_forcing_to(rod).using(
            kelvin_voigt_bending_class(),
            relaxation_time_s=params.kelvin_voigt_pa_s / spec.youngs_modulus_pa,
            time_step_s=dt_s,
            fixed_first=params.base == "driven",
        )
    if params.damping_per_s > 0:
        simulator.dampen(rod).using(
            ea.AnalyticalLinearDamper, uniform_damping_constant=params.damping_per_s, time_step=dt_s
        )
    recorded: dict[str, list] = {"t": [], "xy": [], "energy": []}
    driven = params.base == "driven"

    class Recorder(ea.CallBackBaseClass):
        def make_callback(self, system, time, current_step: int) -> None:
            if current_step % steps_per_output:
                return
            recorded["t"].append(float(time))
            xy = system.position_collection[:2].T.copy()
            if driven:
                xy[0] = 0.0  # the clamp's point: its element's middle, held there
            recorded["xy"].append(xy)
            recorded["energy"].append(_rod_energy(system, spec.gravity_m_s2))

    simulator.collect_diagnostics(rod).using(Recorder)
    simulator.finalize()
    with contextlib.redirect_stdout(io.StringIO()):  # PyElastica prints its final time
        ea.integrate(ea.PositionVerlet(), simulator, params.duration_s, total_steps, progress_bar=False)
    return ReferenceMotion(
        t_s=np.array(recorded["t"]),
        nodes_m=np.array(recorded["xy"]),
        node_s_m=rod_node_s_m(spec, params),
        source=SOURCE_ROD,
        energy_j=np.array(recorded["energy"]),
    )


def rod_element_m(spec: WhipSpec, params: ReferenceParams) -> float:
    """Rest length of the rod's elements: L / n, or L / (n - 1/2) for a clamp centred on the pivot."""
    return spec.length_m / (params.elements - 0.5 if params.base == "driven" else params.elements)


def rod_node_s_m(spec: WhipSpec, params: ReferenceParams) -> np.ndarray:
    """(n + 1,) arc length of each recorded node from the pivot, metres (a driven rod's node 0: the pivot)."""
    if params.base != "driven":
        return np.linspace(0.0, spec.length_m, params.elements + 1)
    element_m = rod_element_m(spec, params)
    return np.concatenate([[0.0], (np.arange(1, params.elements + 1) - 0.5) * element_m])


def _start_geometry(spec: WhipSpec, params: ReferenceParams) -> tuple[np.ndarray, np.ndarray]:
    """Nodes (3, n + 1) and directors (3, 3, n) of the starting shape, each element its rest length.

    Directors as PyElastica's straight rod has them: d1 the plane's normal z,
    d3 the element's tangent, d2 = d3 x d1. A driven rod's first node lies half
    an element behind the pivot, along the base's angle (module docstring).
    """
    count = params.elements
    segment_m = rod_element_m(spec, params)
    offset_m = 0.5 * segment_m if params.base == "driven" else 0.0
    angles = start_angles_rad(spec, params, np.maximum((np.arange(count) + 0.5) * segment_m - offset_m, 0.0))
    nodes = _positions_of(angles, segment_m)
    nodes -= offset_m * np.array([math.cos(angles[0]), math.sin(angles[0])])
    position = np.vstack([nodes.T, np.zeros(count + 1)])
    tangent = np.vstack([np.cos(angles), np.sin(angles), np.zeros(count)])
    normal = np.tile(np.array([[0.0], [0.0], [1.0]]), (1, count))
    directors = np.stack([normal, np.cross(tangent.T, normal.T).T, tangent])
    return position, directors


@functools.cache
def kelvin_voigt_bending_class() -> type:
    """PyElastica forcing of Kelvin-Voigt bending damping (a NoForces subclass; needs PyElastica).

    ``using(cls, relaxation_time_s=tau, time_step_s=dt, fixed_first=False)``: between
    neighbouring elements i and i + 1, a couple tau B_i (omega_{i+1} - omega_i) / l_i about
    the plane's normal (B the rod's bending stiffness E I at the Voronoi point, l its rest
    length, omega the elements' rates about the normal), which is tau B kappa_dot for planar
    bending: the material's bending moment E I (kappa + tau kappa_dot), tau = eta / E. It acts
    on element i + 1 against the relative rate and on element i with it, so it dissipates
    sum tau B (omega_{i+1} - omega_i)^2 / l and never moves the centre of mass.

    The couple is evaluated at the rates the step ends with (backward Euler over the step,
    a tridiagonal solve): explicitly it would be stable only for steps below about
    2 rho l^2 / (4 E tau) (1e-9 / tau s for this whip at 100 elements), while the rotation of an
    element against its neighbours it damps is a mode of ~1e4 rad/s that is then simply
    overdamped, as it is in the material. Those end rates are the ones the whole step gives:
    the balance I (omega' - omega) / h = T + couple(omega') holds the couples T the rod and
    the other forcings already put on each element this step (its bending and shear couples:
    PyElastica computes them before it applies forcings). Without them the elastic couple
    would turn an element by h T / I each step beyond the damped balance (its inertia I is
    tiny), so the rod would bend partly undamped: a bending mode would lose its energy 6-25 %
    slower than tau omega^2 (tau 3-6 ms, steps of 1.25e-5-5e-5 s: the longer, the slower), and
    a rod of 20 elements would blow up at 5e-5 s. With them a cantilever's first
    mode decays at tau omega^2 within 0.3 % at 10-40 elements and steps of 1.25e-5-5e-5 s
    (``tests/unit/test_reference.py``, ``benchmarks/bench_reference.py``); the 0.2-0.3 % it
    falls short is the share of the mode's energy in shear, which the law does not damp.
    ``fixed_first`` holds the first element's rate (a driven base, whose rate the constraint
    sets).
    """
    import numba
    from elastica.external_forces import NoForces

    # Compiled as PyElastica's own kernels are: in NumPy, the dozen small-array calls a step cost more
    # than the undamped rod's whole step.
    torques = numba.njit(cache=True)(_kelvin_voigt_torques)

    class KelvinVoigtBending(NoForces):
        def __init__(self, relaxation_time_s: float, time_step_s: float, fixed_first: bool = False) -> None:
            super().__init__()
            self.relaxation_time_s = float(relaxation_time_s)
            self.time_step_s = float(time_step_s)
            self.fixed_first = bool(fixed_first)

        def apply_torques(self, system, time: float = 0.0) -> None:
            torques(
                system.director_collection,
                system.omega_collection,
                system.mass_second_moment_of_inertia,
                system.dilatation,
                system.bend_matrix,
                system.rest_voronoi_lengths,
                system.internal_torques,
                system.external_torques,
                self.relaxation_time_s,
                self.time_step_s,
                self.fixed_first,
            )

    return KelvinVoigtBending


def _kelvin_voigt_torques(
    directors: np.ndarray,
    omega: np.ndarray,
    inertia: np.ndarray,
    dilatation: np.ndarray,
    bend: np.ndarray,
    rest_voronoi_m: np.ndarray,
    internal_torques: np.ndarray,
    external_torques: np.ndarray,
    relaxation_time_s: float,
    step_s: float,
    fixed_first: bool,
) -> None:
    """Add the Kelvin-Voigt couples of :func:`kelvin_voigt_bending_class` to ``external_torques``.

    Arrays as PyElastica's rod holds them, n elements: ``directors`` (3, 3, n), ``omega``,
    ``internal_torques`` and ``external_torques`` (3, n) in the elements' frames, ``inertia``
    (3, 3, n) kg m, ``dilatation`` (n,), ``bend`` (3, 3, n - 1) N m^2, ``rest_voronoi_m`` (n - 1,).
    Written in loops for numba; it runs as plain Python too.
    """
    n = omega.shape[1]
    rate = np.empty(n)  # rad/s about the plane's normal z
    diagonal = np.empty(n)
    right = np.empty(n)
    for k in range(n):
        # d_j . z for each director j: the plane's normal z in element k's frame.
        z0, z1, z2 = directors[0, 2, k], directors[1, 2, k], directors[2, 2, k]
        rate[k] = z0 * omega[0, k] + z1 * omega[1, k] + z2 * omega[2, k]
        about_z = z0 * z0 * inertia[0, 0, k] + z1 * z1 * inertia[1, 1, k] + z2 * z2 * inertia[2, 2, k]
        effective = about_z / (step_s * dilatation[k])  # N m s: I / h, as PyElastica's update divides
        # Backward Euler needs the rates the step ends with under every couple, not only this one: the
        # elastic and shear couples turn an element within the step, and left out of this balance they
        # would turn it by h T / I undamped (an element's inertia is tiny), bending the rod undamped.
        others = (
            z0 * (internal_torques[0, k] + external_torques[0, k])
            + z1 * (internal_torques[1, k] + external_torques[1, k])
            + z2 * (internal_torques[2, k] + external_torques[2, k])
        )
        diagonal[k] = effective
        right[k] = effective * rate[k] + others
    coupling = np.empty(n - 1)  # N m s: tau B / l between elements k and k + 1
    for k in range(n - 1):
        coupling[k] = relaxation_time_s * bend[0, 0, k] / rest_voronoi_m[k]
        diagonal[k] += coupling[k]
        diagonal[k + 1] += coupling[k]
    upper = -coupling.copy()
    if fixed_first:  # the driven base's element keeps the rate its constraint set
        diagonal[0], upper[0], right[0] = 1.0, 0.0, rate[0]
    # Thomas algorithm (the matrix is diagonally dominant: each row's inertia term is positive).
    for k in range(1, n):
        factor = -coupling[k - 1] / diagonal[k - 1]
        diagonal[k] -= factor * upper[k - 1]
        right[k] -= factor * right[k - 1]
    ended = np.empty(n)
    ended[n - 1] = right[n - 1] / diagonal[n - 1]
    for k in range(n - 2, -1, -1):
        ended[k] = (right[k] - upper[k] * ended[k + 1]) / diagonal[k]
    for k in range(n):
        torque = 0.0
        if k < n - 1:
            torque += coupling[k] * (ended[k + 1] - ended[k])
        if k > 0:
            torque -= coupling[k - 1] * (ended[k] - ended[k - 1])
        if fixed_first and k == 0:
            torque = 0.0
        for j in range(3):
            external_torques[j, k] += directors[j, 2, k] * torque


@functools.cache
def driven_base_class() -> type:
    """PyElastica constraint of a driven base (needs PyElastica): the first element, centred on the
    pivot, turned to :func:`base_angle_rad` about its middle and spun at its rate (both its nodes and
    its director held: a clamp).

    ``using(cls, params=..., spec=..., constrained_position_idx=(0, 1), constrained_director_idx=(0,))``.
    """
    from elastica.boundary_conditions import ConstraintBase

    class DrivenBase(ConstraintBase):
        def __init__(self, *fixed, params: ReferenceParams, spec: WhipSpec, **kwargs) -> None:
            # PyElastica hands the constrained nodes' positions and the element's director first.
            super().__init__(**kwargs)
            self.params, self.spec = params, spec

            self.half_m = 0.5 * rod_element_m(spec, params)

        def constrain_values(self, system, time: np.float64) -> None:
            angle = float(base_angle_rad(self.spec, self.params, np.array([time]))[0])
            tangent = np.array([math.cos(angle), math.sin(angle), 0.0])
            normal = np.array([0.0, 0.0, 1.0])
            # The clamped element turns about its middle, the pivot (module docstring): both its nodes
            # held, or the element's chord would lag its director by the shear the drive's moment makes.
            system.position_collection[..., 0] = -self.half_m * tangent
            system.position_collection[..., 1] = self.half_m * tangent
            system.director_collection[..., 0] = np.stack([normal, np.cross(tangent, normal), tangent])

        def constrain_rates(self, system, time: np.float64) -> None:
            angle = float(base_angle_rad(self.spec, self.params, np.array([time]))[0])
            rate = base_rate_rad_s(self.params, float(time))
            # Node 0 at -h (cos, sin) moves at -h rate (-sin, cos), node 1 the other way.
            normal_velocity = self.half_m * rate * np.array([-math.sin(angle), math.cos(angle), 0.0])
            system.velocity_collection[..., 0] = -normal_velocity
            system.velocity_collection[..., 1] = normal_velocity
            axis = system.director_collection[:, 2, 0]
            system.omega_collection[..., 0] = axis * rate

    return DrivenBase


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
    kelvin_voigt = params.kelvin_voigt_pa_s > 0
    damping = "kelvin-voigt" if kelvin_voigt else "off"
    model = build_model(spec, FALLBACK_ORDER, damping=damping, station_s_m=node_s_m, base=params.base)
    samples = round(params.duration_s * params.output_rate_hz) + 1
    t_s = np.arange(samples) / params.output_rate_hz
    count = whip_links(FALLBACK_ORDER, params.base)  # a driven chain's link 0 is its hub
    centres = (np.arange(count) + 0.5) * spec.length_m / count
    whip = start_angles_rad(spec, params, centres)
    hub = start_angles_rad(spec, params, np.zeros(1 if params.base == "driven" else 0))
    angles = np.concatenate([hub, whip])
    # beta = eta / E is the relaxation time of the material (module docstring).
    beta_scale = params.kelvin_voigt_pa_s / spec.youngs_modulus_pa / KELVIN_VOIGT_UNIT_S
    result = simulate(
        model,
        1.0,
        t_s[1:],
        initial=InitialState(angles, np.zeros(angles.size)),
        damping_scale=beta_scale if kelvin_voigt else 1.0,
        params=SimulationParams(damping=damping, base=params.base),
        drive=reference_drive(spec, params) if params.base == "driven" else None,
    )
    start = _positions_of(whip, spec.length_m / count)
    start_nodes = (
        np.interp(node_s_m, np.linspace(0.0, spec.length_m, count + 1), start[:, 0]),
        np.interp(node_s_m, np.linspace(0.0, spec.length_m, count + 1), start[:, 1]),
    )
    nodes = np.concatenate([np.column_stack(start_nodes)[None], result.stations_m])
    return ReferenceMotion(
        t_s=t_s,
        nodes_m=nodes,
        node_s_m=node_s_m,
        source=SOURCE_PRBM,
        energy_j=np.full(samples, np.nan),
    )


def _positions_of(angles_rad: np.ndarray, segment_m: float) -> np.ndarray:
    """(n + 1, 2) nodes of a polyline of equal segments at ``angles_rad`` from the origin."""
    steps = segment_m * np.column_stack([np.cos(angles_rad), np.sin(angles_rad)])
    return np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])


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
