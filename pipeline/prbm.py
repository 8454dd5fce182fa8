"""The N-R pseudo-rigid-body model (PRBM) of the whip, built as CasADi Functions.

Model (Kwok, Zhong & Du, CAD'18, with the choices of NOTES.md 1-6)
------------------------------------------------------------------
* N + 1 equal rigid links of length l = gamma L, gamma = 1 / (N + 1); link 0
  turns freely about the pivot O (no spring, no friction).
* Each link has mass m_i = m / (N + 1) and, about its centre, the inertia of
  Eq. 10: I_C = m_i r^2 / 4 + m_i l^2 / 12.
* N torsional springs, one per joint between links, all with the stiffness of
  Eq. 3: K = K_theta E I / (gamma L).
* Hysteresis damping generalised from Eq. 12 to every spring joint: a joint
  torque -c_eq (relative rate), with c_eq = eta sqrt(K m_i) (Eq. 12 as
  printed, ``"eq12"``) or eta sqrt(K I_C) (``"consistent"``), times a
  damping scale; or none (``"off"``).
* Gravity along -y.

State and parameters
--------------------
The CasADi state is ``x = [theta (n), theta_dot (n)]`` with n = N + 1 and
*relative* joint angles: theta_0 is the absolute angle of link 0 from the x
axis, theta_j = q_j - q_{j-1} the bend at joint j, so spring j acts on
theta_j alone. :func:`state_from_absolute` and :func:`absolute_from_state`
convert to and from the absolute link angles q (DESIGN.md convention).
The parameter vector is ``p = [log10 K_theta, damping_scale]``.

Equations of motion
-------------------
The forward dynamics are the articulated-body algorithm specialised to a
planar chain of revolute joints: one pass out for kinematics, one pass in
for articulated inertias, one pass out for accelerations. Every pass does a
fixed amount of work per link, so the expression graph grows linearly in N
(a symbolic Lagrangian, or an explicit mass-matrix inverse, grows like N^2 to
N^3 and takes over a minute to build at N = 99).

Accelerations are "conventional": A_i = (alpha_i, a_x, a_y) is the angular
acceleration of link i and the linear acceleration of its proximal joint
P_i, in world axes; wrenches W = (moment about P_i, f_x, f_y).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pipeline.config import DAMPING_LAWS, MAX_ORDER, WhipSpec
from pipeline.errors import PipelineError
from pipeline.records import default_station_s_m


class ModelError(PipelineError, ValueError):
    """The PRBM cannot be built with the requested settings."""


@dataclass(frozen=True, eq=False)
class PrbmModel:
    """A built N-R PRBM.

    Attributes
    ----------
    spec : WhipSpec
        Whip geometry and material.
    order : int
        N, the number of torsional springs; the chain has N + 1 links.
    damping : {"eq12", "consistent", "off"}
        Damping law.
    station_s_m : (S,) float64
        Arc lengths of the stations that :attr:`stations` returns, metres.
    ode : casadi.Function
        ``(x[2n], p[2]) -> xdot[2n]``.
    stations : casadi.Function
        ``(x[2n]) -> xy[2S]`` station positions, interleaved (x_0, y_0, x_1, ...),
        metres, world frame.
    energy : casadi.Function
        ``(x[2n], p[2]) -> [kinetic, gravity, spring]``, joules; gravity
        potential is zero at y = 0.
    """

    spec: WhipSpec
    order: int
    damping: str
    station_s_m: np.ndarray
    ode: ca.Function
    stations: ca.Function
    energy: ca.Function

    @property
    def n_links(self) -> int:
        """Number of rigid links, N + 1."""
        return self.order + 1

    @property
    def link_length_m(self) -> float:
        """Length of each link, gamma L with gamma = 1 / (N + 1) (NOTES.md 1)."""
        return self.spec.length_m / self.n_links

    @property
    def link_mass_kg(self) -> float:
        """Mass of each link, m / (N + 1) (NOTES.md 3)."""
        return self.spec.mass_kg / self.n_links

    @property
    def link_inertia_kg_m2(self) -> float:
        """Link inertia about its centre, Eq. 10: m_i r^2 / 4 + m_i (gamma L)^2 / 12."""
        return link_inertia_kg_m2(self.spec, self.order)

    def spring_stiffness_n_m(self, k_theta: float) -> float:
        """Joint stiffness K = K_theta E I / (gamma L) (Eq. 3), N m/rad."""
        return spring_stiffness_n_m(self.spec, self.order, k_theta)


def link_inertia_kg_m2(spec: WhipSpec, order: int) -> float:
    """Eq. 10: inertia of one link about its centre, kg m^2 (solid rod about a diameter)."""
    n_links = order + 1
    mass_kg = spec.mass_kg / n_links
    length_m = spec.length_m / n_links
    return mass_kg * spec.radius_m**2 / 4.0 + mass_kg * length_m**2 / 12.0


def spring_stiffness_n_m(spec: WhipSpec, order: int, k_theta: float) -> float:
    """Eq. 3: K = K_theta E I / (gamma L) with gamma = 1 / (N + 1), N m/rad."""
    gamma = 1.0 / (order + 1)
    return k_theta * spec.bending_stiffness_n_m2 / (gamma * spec.length_m)


def _check_order(order: int) -> None:
    if isinstance(order, bool) or not isinstance(order, int | np.integer) or not 1 <= order <= MAX_ORDER:
        raise ModelError(f"order: expected an integer in 1..{MAX_ORDER}, got {order!r}")


def state_from_absolute(angles_rad: np.ndarray, rates_rad_s: np.ndarray) -> np.ndarray:
    """Pack absolute link angles and rates into the CasADi state.

    Parameters
    ----------
    angles_rad, rates_rad_s : (n,) float64
        Absolute link angles from the x axis and their rates.

    Returns
    -------
    (2n,) float64
        ``[theta, theta_dot]`` with relative joint angles (module docstring).
    """
    angles = np.asarray(angles_rad, dtype=float)
    rates = np.asarray(rates_rad_s, dtype=float)
    return np.concatenate([np.diff(angles, prepend=0.0), np.diff(rates, prepend=0.0)])


def absolute_from_state(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unpack CasADi states into absolute link angles and rates.

    Parameters
    ----------
    state : (..., 2n) float64
        States, last axis ``[theta, theta_dot]``.

    Returns
    -------
    angles_rad, rates_rad_s : (..., n) float64
    """
    state = np.asarray(state, dtype=float)
    n_links = state.shape[-1] // 2
    return np.cumsum(state[..., :n_links], axis=-1), np.cumsum(state[..., n_links:], axis=-1)


def _damping_coefficient(spec: WhipSpec, order: int, damping: str, stiffness: ca.SX, scale: ca.SX) -> ca.SX:
    """Equivalent viscous damping c_eq of each joint, from the law's entry in :data:`DAMPING_LAWS`."""
    law = DAMPING_LAWS[damping]
    return ca.SX(
        law.coefficient(
            stiffness,
            spec.mass_kg / (order + 1),
            link_inertia_kg_m2(spec, order),
            spec.loss_coefficient,
            scale,
        )
    )


def _absolute_angles(theta: list, theta_dot: list) -> tuple[list, list]:
    """Absolute link angles and rates from relative joint angles and rates (running sums)."""
    angles, rates = [], []
    angle, rate = ca.SX(0.0), ca.SX(0.0)
    for bend, bend_rate in zip(theta, theta_dot, strict=True):
        angle, rate = angle + bend, rate + bend_rate
        angles.append(angle)
        rates.append(rate)
    return angles, rates


def _forward_dynamics(
    theta: list,
    theta_dot: list,
    stiffness: ca.SX,
    damping_c: ca.SX,
    *,
    length_m: float,
    mass_kg: float,
    inertia_kg_m2: float,
    gravity_m_s2: float,
) -> list:
    """Articulated-body algorithm for a planar chain pinned at the origin.

    Returns the relative joint accelerations theta_ddot as a list of SX.
    Per link: M = [[I_P, -m d_y, m d_x], [-m d_y, m, 0], [m d_x, 0, m]] about
    the proximal joint with d = (l/2) u, bias p = (m g d_x, -m w^2 d_x,
    -m w^2 d_y + m g) (velocity terms less gravity). Joint j's transform uses
    r = l u_{j-1}: X = [[1, 0, 0], [-r_y, 1, 0], [r_x, 0, 1]].
    """
    n_links = len(theta)
    half = 0.5 * length_m
    inertia_about_joint = inertia_kg_m2 + mass_kg * half**2

    # Pass 1, outward: absolute angles and rates, link axes.
    angles, omega = _absolute_angles(theta, theta_dot)
    cos_q = [ca.cos(a) for a in angles]
    sin_q = [ca.sin(a) for a in angles]
    torque = [ca.SX(0.0)] + [-stiffness * theta[j] - damping_c * theta_dot[j] for j in range(1, n_links)]

    # Rigid-body inertia (6 unique entries of a symmetric 3x3) and bias per link.
    def rigid(j: int) -> tuple[list, list]:
        d_x, d_y = half * cos_q[j], half * sin_q[j]
        w2 = omega[j] ** 2
        inertia = [inertia_about_joint, -mass_kg * d_y, mass_kg * d_x, mass_kg, 0.0, mass_kg]
        bias = [
            mass_kg * gravity_m_s2 * d_x,
            -mass_kg * w2 * d_x,
            -mass_kg * w2 * d_y + mass_kg * gravity_m_s2,
        ]
        return inertia, bias

    # Pass 2, inward. IA entries: [00, 01, 02, 11, 12, 22].
    art_inertia: list = [None] * n_links
    art_bias: list = [None] * n_links
    column: list = [None] * n_links  # U_j = IA_j[:, 0]
    inv_d: list = [None] * n_links
    u_term: list = [None] * n_links
    lever: list = [None] * n_links  # r = l u_{j-1}
    velocity_acc: list = [None] * n_links  # c_j (linear part)
    for j in range(n_links):
        art_inertia[j], art_bias[j] = rigid(j)
    for j in range(n_links - 1, 0, -1):
        ia, pa = art_inertia[j], art_bias[j]
        r_x, r_y = length_m * cos_q[j - 1], length_m * sin_q[j - 1]
        w2p = omega[j - 1] ** 2
        c_x, c_y = -w2p * r_x, -w2p * r_y
        lever[j], velocity_acc[j] = (r_x, r_y), (c_x, c_y)
        column[j] = (ia[0], ia[1], ia[2])
        inv_d[j] = 1.0 / ia[0]
        u_term[j] = torque[j] - pa[0]
        # Ia = IA - U U^T / D has a zero first row and column; B is its 2x2 force block.
        b11 = ia[3] - ia[1] * ia[1] * inv_d[j]
        b12 = ia[4] - ia[1] * ia[2] * inv_d[j]
        b22 = ia[5] - ia[2] * ia[2] * inv_d[j]
        # pa' = pA + Ia c + U u / D, force part only needed beyond the moment.
        scale_u = u_term[j] * inv_d[j]
        pa_n = torque[j]  # pA_0 + D u / D: the joint passes on exactly its own torque
        pa_x = pa[1] + b11 * c_x + b12 * c_y + ia[1] * scale_u
        pa_y = pa[2] + b12 * c_x + b22 * c_y + ia[2] * scale_u
        # X^T Ia X = [[rho^T B rho, rho^T B], [B rho, B]] with rho = (-r_y, r_x).
        rho_x, rho_y = -r_y, r_x
        brho_x = b11 * rho_x + b12 * rho_y
        brho_y = b12 * rho_x + b22 * rho_y
        parent_ia, parent_pa = art_inertia[j - 1], art_bias[j - 1]
        art_inertia[j - 1] = [
            parent_ia[0] + rho_x * brho_x + rho_y * brho_y,
            parent_ia[1] + brho_x,
            parent_ia[2] + brho_y,
            parent_ia[3] + b11,
            parent_ia[4] + b12,
            parent_ia[5] + b22,
        ]
        art_bias[j - 1] = [
            parent_pa[0] + pa_n + rho_x * pa_x + rho_y * pa_y,
            parent_pa[1] + pa_x,
            parent_pa[2] + pa_y,
        ]

    # Pass 3, outward. The pivot is fixed, so link 0 has no parent acceleration.
    theta_ddot = [(torque[0] - art_bias[0][0]) / art_inertia[0][0]]
    acc = (theta_ddot[0], ca.SX(0.0), ca.SX(0.0))
    for j in range(1, n_links):
        (r_x, r_y), (c_x, c_y) = lever[j], velocity_acc[j]
        alpha_p = acc[0]
        acc_x = acc[1] - alpha_p * r_y + c_x
        acc_y = acc[2] + alpha_p * r_x + c_y
        u0, u1, u2 = column[j]
        joint_acc = (u_term[j] - (u0 * alpha_p + u1 * acc_x + u2 * acc_y)) * inv_d[j]
        theta_ddot.append(joint_acc)
        acc = (alpha_p + joint_acc, acc_x, acc_y)
    return theta_ddot


def _station_expressions(angles: list, station_s_m: np.ndarray, length_m: float) -> list:
    """Positions of arc-length stations along the rigid chain, interleaved x, y.

    Station s lies on link j = min(floor(s / l), N) at distance s - j l from
    that link's proximal joint (NOTES.md 7).
    """
    n_links = len(angles)
    cos_q = [ca.cos(a) for a in angles]
    sin_q = [ca.sin(a) for a in angles]
    joint_x, joint_y = [ca.SX(0.0)], [ca.SX(0.0)]
    for j in range(n_links - 1):
        joint_x.append(joint_x[-1] + length_m * cos_q[j])
        joint_y.append(joint_y[-1] + length_m * sin_q[j])
    out = []
    for s_m in station_s_m:
        j = min(int(np.floor(s_m / length_m + 1e-12)), n_links - 1)
        along = float(s_m - j * length_m)
        out += [joint_x[j] + along * cos_q[j], joint_y[j] + along * sin_q[j]]
    return out


def _energy_expressions(
    angles: list,
    rates: list,
    theta: list,
    stiffness: ca.SX,
    *,
    length_m: float,
    mass_kg: float,
    inertia_kg_m2: float,
    gravity_m_s2: float,
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Kinetic, gravitational and spring energy of the chain, joules."""
    kinetic, gravity = ca.SX(0.0), ca.SX(0.0)
    joint_x, joint_y = ca.SX(0.0), ca.SX(0.0)
    joint_vx, joint_vy = ca.SX(0.0), ca.SX(0.0)
    half = 0.5 * length_m
    for angle, rate in zip(angles, rates, strict=True):
        cos_q, sin_q = ca.cos(angle), ca.sin(angle)
        centre_vx = joint_vx - half * rate * sin_q
        centre_vy = joint_vy + half * rate * cos_q
        kinetic += 0.5 * mass_kg * (centre_vx**2 + centre_vy**2) + 0.5 * inertia_kg_m2 * rate**2
        gravity += mass_kg * gravity_m_s2 * (joint_y + half * sin_q)
        joint_x, joint_y = joint_x + length_m * cos_q, joint_y + length_m * sin_q
        joint_vx, joint_vy = joint_vx - length_m * rate * sin_q, joint_vy + length_m * rate * cos_q
    spring = 0.5 * stiffness * sum(t**2 for t in theta[1:])
    return kinetic, gravity, spring


def build_model(
    spec: WhipSpec,
    order: int,
    *,
    damping: str = "eq12",
    station_s_m: np.ndarray | None = None,
) -> PrbmModel:
    """Build the N-R PRBM's equations of motion as CasADi Functions.

    Parameters
    ----------
    spec : WhipSpec
        Whip geometry and material.
    order : int
        N in 1..MAX_ORDER: N springs and N + 1 links.
    damping : {"eq12", "consistent", "off"}
        Damping law (NOTES.md 5); the damping scale is a runtime parameter.
    station_s_m : (S,) array_like, optional
        Arc lengths, metres, of the stations to output; default the 11
        stations s_k = k L / 10.

    Returns
    -------
    PrbmModel

    Raises
    ------
    ModelError
        For an order outside 1..MAX_ORDER, an unknown damping law, or stations
        outside [0, L].
    """
    _check_order(order)
    if damping not in DAMPING_LAWS:
        laws = ", ".join(repr(name) for name in DAMPING_LAWS)
        raise ModelError(f"damping: expected one of {laws}, got {damping!r}")
    stations = default_station_s_m(spec.length_m) if station_s_m is None else np.asarray(station_s_m, float)
    if (
        stations.ndim != 1
        or stations.size == 0
        or stations.min() < 0
        or stations.max() > spec.length_m * (1 + 1e-12)
    ):
        raise ModelError(f"station_s_m: expected arc lengths in [0, {spec.length_m}] m, got {stations!r}")
    stations = stations.copy()
    stations.flags.writeable = False

    n_links = order + 1
    geometry = {
        "length_m": spec.length_m / n_links,
        "mass_kg": spec.mass_kg / n_links,
        "inertia_kg_m2": link_inertia_kg_m2(spec, order),
        "gravity_m_s2": spec.gravity_m_s2,
    }
    x = ca.SX.sym("x", 2 * n_links)
    p = ca.SX.sym("p", 2)
    theta = [x[j] for j in range(n_links)]
    theta_dot = [x[n_links + j] for j in range(n_links)]
    stiffness = 10 ** p[0] * spring_stiffness_n_m(spec, order, 1.0)
    damping_c = _damping_coefficient(spec, order, damping, stiffness, p[1])
    theta_ddot = _forward_dynamics(theta, theta_dot, stiffness, damping_c, **geometry)
    ode = ca.Function("prbm_ode", [x, p], [ca.vertcat(*theta_dot, *theta_ddot)], ["x", "p"], ["xdot"])

    angles, rates = _absolute_angles(theta, theta_dot)
    station_xy = _station_expressions(angles, stations, geometry["length_m"])
    stations_fn = ca.Function("prbm_stations", [x], [ca.vertcat(*station_xy)], ["x"], ["xy"])
    energy_terms = _energy_expressions(angles, rates, theta, stiffness, **geometry)
    energy = ca.Function("prbm_energy", [x, p], [ca.vertcat(*energy_terms)], ["x", "p"], ["energy"])
    return PrbmModel(
        spec=spec,
        order=order,
        damping=damping,
        station_s_m=stations,
        ode=ode,
        stations=stations_fn,
        energy=energy,
    )
