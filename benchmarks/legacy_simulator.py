"""The simulator as it was before the compiled, formulation-aware integrators: the baseline.

Kept as it was in what matters for speed (the articulated-body ODE in
relative angles built one scalar operation at a time, and one CVODES BDF
integrator with a dense Newton matrix and CasADi's defaults) so that
``bench_simulate.py`` can time "before" beside "after" in the same run.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from pipeline.config import SimulationParams, WhipSpec
from pipeline.prbm import _damping_coefficient, link_inertia_kg_m2, spring_stiffness_n_m
from pipeline.records import default_station_s_m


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
    that link's proximal joint.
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


def legacy_model(spec: WhipSpec, order: int, damping: str) -> tuple[ca.Function, ca.Function, ca.Function]:
    """(ode, stations, energy) built as ``pipeline.prbm.build_model`` built them."""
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
    station_xy = _station_expressions(angles, default_station_s_m(spec.length_m), geometry["length_m"])
    stations = ca.Function("prbm_stations", [x], [ca.vertcat(*station_xy)], ["x"], ["xy"])
    energy_terms = _energy_expressions(angles, rates, theta, stiffness, **geometry)
    energy = ca.Function("prbm_energy", [x, p], [ca.vertcat(*energy_terms)], ["x", "p"], ["energy"])
    return ode, stations, energy


def legacy_integrator(ode: ca.Function, t_s: np.ndarray, params: SimulationParams) -> ca.Function:
    """CVODES (BDF, dense Newton matrix, default linear solver) with outputs at ``t_s``."""
    x = ca.SX.sym("x", ode.size1_in(0))
    p = ca.SX.sym("p", 2)
    options = {
        "abstol": params.atol,
        "reltol": params.rtol,
        "max_num_steps": params.max_num_steps,
        "disable_internal_warnings": True,
    }
    return ca.integrator("prbm_cvodes", "cvodes", {"x": x, "p": p, "ode": ode(x, p)}, 0.0, list(t_s), options)
