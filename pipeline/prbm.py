"""The N-R pseudo-rigid-body model (PRBM) of the whip, built as CasADi Functions.

Model (Kwok, Zhong & Du, CAD'18)
--------------------------------
* N + 1 equal rigid links of length l = gamma L, gamma = 1 / (N + 1); link 0
  turns freely about the pivot O (no spring, no friction).
* Each link has mass m_i = m / (N + 1) and, about its centre, the inertia of
  Eq. 10: I_C = m_i r^2 / 4 + m_i l^2 / 12.
* N torsional springs, one per joint between links, all with the stiffness of
  Eq. 3: K = K_theta E I / (gamma L).
* Hysteresis damping generalised from Eq. 12 to every spring joint: a joint
  torque -c_eq (relative rate), with c_eq = eta sqrt(K m_i) (Eq. 12 as
  printed, ``"eq12"``) or eta sqrt(K I_C) (``"consistent"``), times a
  damping scale; stiffness-proportional (Kelvin-Voigt) c = beta K
  (``"kelvin-voigt"``, the scale is beta in ms); or none (``"off"``).
* Gravity along -y.
* The base: link 0 turns freely about the pivot (``base="free"``, the
  paper's), or its angle is prescribed (``base="driven"``: a motor swings the
  whip; the N joints beyond respond). A driven model takes the base link's
  angular acceleration as an input ``u`` (rad/s^2); whatever torque the motor
  needs is not modelled.

A driven base: the clamp as a Hencky bar chain
----------------------------------------------
A free pivot carries no moment, so the part of the whip between the pivot and
the first spring (half a link) may as well be rigid: the paper's N + 1 equal
links converge to the rod. A clamp carries the largest bending moment of the
whole whip, and a rigid first link of length gamma L there leaves the root
unable to bend over that length: the chain is too stiff by O(1/N) and the fit
makes up for it with a K_theta that creeps up to the rod's only slowly
(measured on the clamped Cosserat rod: 0.46 at 9R, 0.74 at 19R). A soft whip
clamped near horizontal bends most of all right at its root.

So a driven model is the Hencky bar chain of a clamped beam: its link 0 is the
motor's hub, of zero length and mass, turned by the drive; the whip is N equal
links of length l = L / N (gamma = 1 / N), each a joint's element centred on
the joint, with N springs: one at the clamp (s = 0) between the hub and the
first link, which stands for the bending of the first half element only and so
has the stiffness 2 E I / l that a length l / 2 implies, and N - 1 interior
springs E I / l at s = l, 2 l, ... (each K_theta times those: Eq. 3 with the
driven chain's gamma). The state keeps its size 2 (N + 1): the hub's angle and
rate, then the bends of the N joints; the damping laws apply joint by joint to
each joint's own stiffness (Kelvin-Voigt's c = beta K then holds at the clamp
too).

State and parameters
--------------------
The public state is ``x = [theta (n), theta_dot (n)]`` with n = N + 1 and
*relative* joint angles: theta_0 is the absolute angle of link 0 from the x
axis, theta_j = q_j - q_{j-1} the bend at joint j, so spring j acts on
theta_j alone. :func:`state_from_absolute` and :func:`absolute_from_state`
convert to and from the absolute link angles q (DESIGN.md convention).
The parameter vector is ``p = [log10 K_theta, damping_scale]``.

Two formulations of the same equations of motion
------------------------------------------------
``ode``
    Explicit ODE in the public state: the articulated-body algorithm
    specialised to a planar chain of revolute joints (one pass out for
    kinematics, one pass in for articulated inertias, one pass out for
    accelerations). Every pass does a fixed amount of work per link, so the
    expression graph grows linearly in N, but every acceleration depends on
    every state: its Jacobian is dense (2n x 2n).
``dae``
    Semi-explicit index-1 DAE in *absolute* angles and rates with the link
    accelerations, joint forces and joint accelerations as algebraic
    variables: the Newton-Euler equations of each link, which only couple
    neighbouring links. Its Jacobian is banded, so an implicit integrator's
    Newton step costs O(N) instead of a dense O(N^3) factorisation.

Accelerations in ``ode`` are "conventional": A_i = (alpha_i, a_x, a_y) is the
angular acceleration of link i and the linear acceleration of its proximal
joint P_i, in world axes; wrenches W = (moment about P_i, f_x, f_y).

The expressions are assembled from small per-link CasADi Functions and
whole-vector operations: each Python-level CasADi operation costs tens of
microseconds, so building a 99R model scalar by scalar would take most of a
second.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from pipeline.config import BASES, DAMPING_LAWS, MAX_ORDER, WhipSpec
from pipeline.errors import PipelineError
from pipeline.records import default_station_s_m

ALGEBRAIC_PER_LINK = 5
"""Algebraic variables of each link in :attr:`PrbmModel.dae` (link 0 has 2 fewer)."""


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
    damping : str
        Damping law, a key of :data:`pipeline.config.DAMPING_LAWS`.
    station_s_m : (S,) float64
        Arc lengths of the stations that :attr:`stations` returns, metres.
    base : {"free", "driven"}
        Whether link 0 turns freely about the pivot or its angle is prescribed.
    ode : casadi.Function
        ``(x[2n], p[2]) -> xdot[2n]`` in the public (relative-angle) state; a
        driven model takes ``(x, p, u[1])``, u the base link's angular
        acceleration, rad/s^2.
    stations : casadi.Function
        ``(x[2n]) -> xy[2S]`` station positions, interleaved (x_0, y_0, x_1, ...),
        metres, world frame.
    energy : casadi.Function
        ``(x[2n], p[2]) -> [kinetic, gravity, spring]``, joules; gravity
        potential is zero at y = 0.
    dae : casadi.Function
        ``(x[2n], z[5n - 2], p[2]) -> (ode[2n], alg[5n - 2])``, the Newton-Euler
        DAE (a driven model: ``(x, z, p, u[1])``, as ``ode``). ``x = [q (n),
        w (n)]`` holds *absolute* link angles (rad) and rates (rad/s); ``ode = [w,
        alpha]``. Per link i, z holds
        ``[a_x, a_y, alpha, f_x, f_y]`` (link 0 without ``a_x, a_y``): the
        acceleration of its proximal joint (m/s^2, zero at the pivot), its
        angular acceleration (rad/s^2) and the force its parent exerts on it
        at that joint divided by the link mass (m/s^2). ``alg`` is linear in
        z, one equation per variable in the same order, in m/s^2.
    """

    spec: WhipSpec
    order: int
    damping: str
    station_s_m: np.ndarray
    ode: ca.Function
    stations: ca.Function
    energy: ca.Function
    dae: ca.Function
    base: str = "free"

    @property
    def n_controls(self) -> int:
        """Inputs ``u`` of :attr:`ode` and :attr:`dae`: 1 for a driven base (its acceleration), else 0."""
        return 1 if self.base == "driven" else 0

    @property
    def n_links(self) -> int:
        """Number of rigid links, N + 1 (a driven model's first is its zero-length hub)."""
        return self.order + 1

    @property
    def whip_links(self) -> int:
        """Links that make up the whip: N + 1 for a free base, N for a driven one (module docstring)."""
        return whip_links(self.order, self.base)

    @property
    def n_algebraic(self) -> int:
        """Number of algebraic variables of :attr:`dae`, 5 (N + 1) - 2."""
        return ALGEBRAIC_PER_LINK * self.n_links - 2

    @property
    def link_length_m(self) -> float:
        """Length of each of the whip's links, gamma L: L / (N + 1), or L / N for a driven base."""
        return self.spec.length_m / self.whip_links

    @property
    def link_mass_kg(self) -> float:
        """Mass of each of the whip's links: the whip's mass shared equally among them."""
        return self.spec.mass_kg / self.whip_links

    @property
    def link_inertia_kg_m2(self) -> float:
        """Inertia of one of the whip's links about its centre, Eq. 10: m_i r^2 / 4 + m_i (gamma L)^2 / 12."""
        return link_inertia_kg_m2(self.spec, self.order, base=self.base)

    @property
    def is_undamped(self) -> bool:
        """Whether the damping law gives no joint damping for any parameters."""
        probe = _damping_coefficient(
            self.spec, self.order, self.damping, ca.SX.sym("k"), ca.SX.sym("s"), base=self.base
        )
        return bool(probe.is_zero())

    def spring_stiffness_n_m(self, k_theta: float) -> float:
        """Stiffness of an interior joint, K = K_theta E I / (gamma L) (Eq. 3), N m/rad."""
        return spring_stiffness_n_m(self.spec, self.order, k_theta, base=self.base)

    def joint_stiffness_n_m(self, k_theta: float) -> np.ndarray:
        """(N,) stiffness of joints 1 .. N, N m/rad: K each, a driven model's clamp 2 K (module docstring)."""
        return self.spring_stiffness_n_m(k_theta) * joint_weights(self.order, self.base)


def whip_links(order: int, base: str = "free") -> int:
    """Equal links that make up the whip: N + 1 behind a free pivot, N behind a driven hub."""
    return order if base == "driven" else order + 1


def joint_weights(order: int, base: str = "free") -> np.ndarray:
    """(N,) each joint's stiffness over K: 1, and at a driven model's clamp 4 N / (2 N - 1).

    The clamp's spring stands for the first half element (Hencky's 2 E I / l as N grows); at finite
    N its weight is the one with which the chain's tip sags under its own weight exactly as much as
    the clamped beam's, q L^4 / (8 E I) (small deflections): the N - 1 interior springs give
    q L^4 (1 - 1/N)^2 / (8 E I) of it, the clamp's the rest, q L^4 (2 N - 1) / (8 N^2 E I), which
    needs w K = 4 N E I / ((2 N - 1) l). (A uniform load because gravity is what bends the whip most.)
    """
    weights = np.ones(order)
    if base == "driven":
        weights[0] = 4.0 * order / (2.0 * order - 1.0)
    return weights


def link_inertia_kg_m2(spec: WhipSpec, order: int, *, base: str = "free") -> float:
    """Eq. 10: inertia of one of the whip's links about its centre, kg m^2 (solid rod about a diameter)."""
    n_links = whip_links(order, base)
    mass_kg = spec.mass_kg / n_links
    length_m = spec.length_m / n_links
    return mass_kg * spec.radius_m**2 / 4.0 + mass_kg * length_m**2 / 12.0


def spring_stiffness_n_m(spec: WhipSpec, order: int, k_theta: float, *, base: str = "free") -> float:
    """Eq. 3: K = K_theta E I / (gamma L), gamma = 1 / (N + 1) (a driven base: 1 / N), N m/rad.

    The stiffness of an interior joint; a driven model's clamp has twice it (:func:`joint_weights`).
    """
    gamma = 1.0 / whip_links(order, base)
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


def _damping_coefficient(
    spec: WhipSpec, order: int, damping: str, stiffness: ca.SX, scale: ca.SX, *, base: str = "free"
) -> ca.SX:
    """Equivalent viscous damping c_eq of each joint, from the law's entry in :data:`DAMPING_LAWS`.

    Eq. 12 gives the hysteresis loss of a flexure as an equivalent viscous
    damping; it is applied at every spring joint with the link's mass
    (``"eq12"``, as printed) or, so that c_eq has the units of a rotational
    damping, the link's inertia (``"consistent"``). ``"off"`` must come out
    as an exact zero: :attr:`PrbmModel.is_undamped` tests for it to choose
    the integrator.
    """
    law = DAMPING_LAWS[damping]
    return ca.SX(
        law.coefficient(
            stiffness,
            spec.mass_kg / whip_links(order, base),
            link_inertia_kg_m2(spec, order, base=base),
            spec.loss_coefficient,
            scale,
        )
    )


def _shift_down(vector: ca.SX) -> ca.SX:
    """``[0, v_0, ..., v_{n-2}]``: the value of the previous link (zero before link 0)."""
    return ca.vertcat(ca.SX.zeros(1), vector[:-1])


def _shift_up(vector: ca.SX) -> ca.SX:
    """``[v_1, ..., v_{n-1}, 0]``: the value of the next link (zero past the tip)."""
    return ca.vertcat(vector[1:], ca.SX.zeros(1))


Scalars = float | ca.DM
"""A property of every link: one value for all, or (n,) DM, one per link (a driven model's hub)."""


def _largest(value: Scalars) -> float:
    """The largest of a per-link property: that of the whip's links (a hub has none)."""
    return float(ca.mmax(value)) if isinstance(value, ca.DM) else float(value)


def _link_lengths(n_links: int, length_m: float, *, hub: bool) -> Scalars:
    """Every link's length: ``length_m``, after a zero-length hub if there is one."""
    return ca.DM([0.0] + [length_m] * (n_links - 1)) if hub else length_m


def _geometry(spec: WhipSpec, order: int, base: str) -> dict:
    """Link length, mass and inertia (one value, or per link behind a driven hub) and gravity."""
    n_links, count = order + 1, whip_links(order, base)
    length_m, mass_kg = spec.length_m / count, spec.mass_kg / count
    inertia = link_inertia_kg_m2(spec, order, base=base)
    if base != "driven":
        return {
            "length_m": length_m,
            "mass_kg": mass_kg,
            "inertia_kg_m2": inertia,
            "gravity_m_s2": spec.gravity_m_s2,
        }
    behind_hub = ca.DM([0.0, *([1.0] * count)])  # the hub has no mass
    return {
        "length_m": _link_lengths(n_links, length_m, hub=True),
        "mass_kg": behind_hub * mass_kg,
        "inertia_kg_m2": behind_hub * inertia,
        "gravity_m_s2": spec.gravity_m_s2,
    }


def _joint_torques(theta: ca.SX, theta_dot: ca.SX, stiffness: ca.SX, damping_c: ca.SX) -> ca.SX:
    """(n,) torque of joint j on link j, N m: zero at the free pivot, spring and damper elsewhere."""
    return ca.vertcat(ca.SX.zeros(1), -stiffness * theta[1:] - damping_c * theta_dot[1:])


def _inward_step() -> ca.Function:
    """One link of the articulated-body inward pass, as a Function inlined into the ODE.

    ``(ia[6], pa[3], torque, r[2], w2_parent, parent_ia[6], parent_pa[3])
    -> (parent_ia[6], parent_pa[3], coefficients[5])``: ``ia, pa`` are the
    articulated inertia (entries 00, 01, 02, 11, 12, 22) and bias of link j,
    ``r = l u_{j-1}`` the lever of joint j from the parent's joint, and the
    coefficients ``[U (3), 1 / D, u]`` what the outward pass needs.
    """
    ia, pa = ca.SX.sym("ia", 6), ca.SX.sym("pa", 3)
    torque, r, w2p = ca.SX.sym("torque"), ca.SX.sym("r", 2), ca.SX.sym("w2p")
    parent_ia, parent_pa = ca.SX.sym("parent_ia", 6), ca.SX.sym("parent_pa", 3)
    c_x, c_y = -w2p * r[0], -w2p * r[1]
    inv_d = 1.0 / ia[0]
    u_term = torque - pa[0]
    # Ia = IA - U U^T / D has a zero first row and column; B is its 2x2 force block.
    b11 = ia[3] - ia[1] * ia[1] * inv_d
    b12 = ia[4] - ia[1] * ia[2] * inv_d
    b22 = ia[5] - ia[2] * ia[2] * inv_d
    # pa' = pA + Ia c + U u / D; its moment is exactly the joint's own torque.
    scale_u = u_term * inv_d
    pa_x = pa[1] + b11 * c_x + b12 * c_y + ia[1] * scale_u
    pa_y = pa[2] + b12 * c_x + b22 * c_y + ia[2] * scale_u
    # X^T Ia X = [[rho^T B rho, rho^T B], [B rho, B]] with rho = (-r_y, r_x).
    rho_x, rho_y = -r[1], r[0]
    brho_x = b11 * rho_x + b12 * rho_y
    brho_y = b12 * rho_x + b22 * rho_y
    new_ia = parent_ia + ca.vertcat(rho_x * brho_x + rho_y * brho_y, brho_x, brho_y, b11, b12, b22)
    new_pa = parent_pa + ca.vertcat(torque + rho_x * pa_x + rho_y * pa_y, pa_x, pa_y)
    coefficients = ca.vertcat(ia[0], ia[1], ia[2], inv_d, u_term)
    return ca.Function(
        "aba_inward", [ia, pa, torque, r, w2p, parent_ia, parent_pa], [new_ia, new_pa, coefficients]
    )


def _outward_step() -> ca.Function:
    """One link of the articulated-body outward pass.

    ``(acc[3], r[2], w2_parent, coefficients[5]) -> (joint_acc, acc[3])``:
    from the parent's acceleration (alpha, a_x, a_y at its joint) to joint
    j's relative acceleration and link j's acceleration.
    """
    acc, r, w2p, coefficients = ca.SX.sym("acc", 3), ca.SX.sym("r", 2), ca.SX.sym("w2p"), ca.SX.sym("k", 5)
    alpha_p = acc[0]
    acc_x = acc[1] - alpha_p * r[1] - w2p * r[0]
    acc_y = acc[2] + alpha_p * r[0] - w2p * r[1]
    u0, u1, u2, inv_d, u_term = (coefficients[i] for i in range(5))
    joint_acc = (u_term - (u0 * alpha_p + u1 * acc_x + u2 * acc_y)) * inv_d
    return ca.Function(
        "aba_outward", [acc, r, w2p, coefficients], [joint_acc, ca.vertcat(alpha_p + joint_acc, acc_x, acc_y)]
    )


def _forward_dynamics(
    theta: ca.SX,
    theta_dot: ca.SX,
    stiffness: ca.SX,
    damping_c: ca.SX,
    *,
    length_m: Scalars,
    mass_kg: Scalars,
    inertia_kg_m2: Scalars,
    gravity_m_s2: float,
    base_acceleration: ca.SX | None = None,
    extra_torque: ca.SX | None = None,
) -> ca.SX:
    """Articulated-body algorithm for a planar chain pinned at the origin.

    Returns the (n,) relative joint accelerations theta_ddot, rad/s^2. With
    ``base_acceleration`` the base joint is driven: its acceleration is given
    instead of found from its (zero) torque, and the outward pass starts from it.
    ``extra_torque`` (n,), N m, is added to every joint's torque (a symbol to
    differentiate by: d theta_ddot / d torque is the inverse mass matrix).
    Per link: M = [[I_P, -m d_y, m d_x], [-m d_y, m, 0], [m d_x, 0, m]] about
    the proximal joint with d = (l/2) u, bias p = (m g d_x, -m w^2 d_x,
    -m w^2 d_y + m g) (velocity terms less gravity). Joint j's transform uses
    r = l u_{j-1}: X = [[1, 0, 0], [-r_y, 1, 0], [r_x, 0, 1]]. The link's length,
    mass and inertia are one value for every link, or (n,) DM (a driven model's hub).
    """
    n_links = theta.numel()
    half = 0.5 * length_m
    # Pass 1, outward: absolute angles and rates, link axes.
    angles, omega = ca.cumsum(theta), ca.cumsum(theta_dot)
    cos_q, sin_q = ca.cos(angles), ca.sin(angles)
    w2 = omega**2
    torque = _joint_torques(theta, theta_dot, stiffness, damping_c)
    if extra_torque is not None:
        torque = torque + extra_torque
    d_x, d_y = half * cos_q, half * sin_q
    ones = ca.SX.ones(n_links)
    rigid_ia = ca.horzcat(
        (inertia_kg_m2 + mass_kg * half**2) * ones,
        -mass_kg * d_y,
        mass_kg * d_x,
        mass_kg * ones,
        ca.SX.zeros(n_links),
        mass_kg * ones,
    ).T
    rigid_pa = ca.horzcat(
        mass_kg * gravity_m_s2 * d_x, -mass_kg * w2 * d_x, -mass_kg * w2 * d_y + mass_kg * gravity_m_s2
    ).T
    lever = ca.horzcat(length_m * cos_q, length_m * sin_q).T  # column j: l u_j, the lever of joint j + 1
    # Pass 2, inward.
    inward = _inward_step()
    art_ia, art_pa = rigid_ia[:, n_links - 1], rigid_pa[:, n_links - 1]
    coefficients: list = [None] * n_links
    for j in range(n_links - 1, 0, -1):
        art_ia, art_pa, coefficients[j] = inward(
            art_ia, art_pa, torque[j], lever[:, j - 1], w2[j - 1], rigid_ia[:, j - 1], rigid_pa[:, j - 1]
        )
    # Pass 3, outward. The pivot is fixed, so link 0 has no parent acceleration.
    outward = _outward_step()
    free = (torque[0] - art_pa[0]) / art_ia[0]
    theta_ddot = [free if base_acceleration is None else base_acceleration]
    acc = ca.vertcat(theta_ddot[0], 0.0, 0.0)
    for j in range(1, n_links):
        joint_acc, acc = outward(acc, lever[:, j - 1], w2[j - 1], coefficients[j])
        theta_ddot.append(joint_acc)
    return ca.vertcat(*theta_ddot)


def _newton_euler_residual(
    q: ca.SX,
    w: ca.SX,
    z: ca.SX,
    stiffness: ca.SX,
    damping_c: ca.SX,
    *,
    length_m: Scalars,
    mass_kg: Scalars,
    inertia_kg_m2: Scalars,
    gravity_m_s2: float,
    base_acceleration: ca.SX | None = None,
) -> tuple[ca.SX, ca.SX]:
    """Newton-Euler equations of every link, in absolute angles (layout of :attr:`PrbmModel.dae`).

    Link i with axis e = (cos q, sin q), normal n = (-sin q, cos q), proximal
    joint acceleration a_i (a_0 = 0), angular acceleration alpha_i and
    tangential term t_i = alpha_i n_i - w_i^2 e_i; f_i is the force of link
    i - 1 on link i over m, the mass of a whip link (f_{N+1} = 0 at the free tip);
    links of other masses m_i and lengths l_i (a driven model's massless hub)
    scale by mu_i = m_i / m and lambda_i = l_i / l:

    * joint kinematics  a_{i+1} = a_i + l_i t_i
    * Newton            mu_i (a_i + (l_i/2) t_i) = f_i - f_{i+1} - mu_i g y
    * Euler, over m l   (I_i / (m l)) alpha_i = (tau_i - tau_{i+1}) / (m l)
                        - (lambda_i / 2) e_i x (f_i + f_{i+1})

    With ``base_acceleration`` u (a driven base), link 0's Euler equation,
    which would give the motor's torque, is replaced by l (alpha_0 - u) = 0.

    Returns
    -------
    alpha : (n,) SX
        Angular accelerations (the algebraic variables that are w's derivatives).
    residual : (5n - 2,) SX
        Zero on the solution, m/s^2.
    """
    padded = ca.vertcat(ca.SX.zeros(2), z)  # a_0 = 0 at the pivot
    a_x, a_y, alpha, f_x, f_y = (padded[k::ALGEBRAIC_PER_LINK] for k in range(ALGEBRAIC_PER_LINK))
    cos_q, sin_q = ca.cos(q), ca.sin(q)
    w2 = w**2
    t_x, t_y = -alpha * sin_q - w2 * cos_q, alpha * cos_q - w2 * sin_q
    next_f_x, next_f_y = _shift_up(f_x), _shift_up(f_y)
    bend, bend_rate = q - _shift_down(q), w - _shift_down(w)
    torque = _joint_torques(bend, bend_rate, stiffness, damping_c)
    whip_mass_kg, whip_length_m = _largest(mass_kg), _largest(length_m)
    mass_ratio, length_ratio = mass_kg / whip_mass_kg, length_m / whip_length_m
    moment_l = whip_mass_kg * whip_length_m
    half = 0.5 * length_m
    kinematics_x = a_x - _shift_down(a_x) - _shift_down(length_m * t_x)
    kinematics_y = a_y - _shift_down(a_y) - _shift_down(length_m * t_y)
    euler = (
        (inertia_kg_m2 / moment_l) * alpha
        - (torque - _shift_up(torque)) / moment_l
        + 0.5 * length_ratio * (cos_q * (f_y + next_f_y) - sin_q * (f_x + next_f_x))
    )
    if base_acceleration is not None:
        euler = ca.vertcat(whip_length_m * (alpha[0] - base_acceleration), euler[1:])
    newton_x = mass_ratio * (a_x + half * t_x) - f_x + next_f_x
    newton_y = mass_ratio * (a_y + half * t_y) - f_y + next_f_y + mass_ratio * gravity_m_s2
    rows = ca.horzcat(kinematics_x, kinematics_y, euler, newton_x, newton_y).T
    return alpha, ca.vec(rows)[2:]  # link 0 has no joint kinematics


def _joint_positions(cos_q: ca.SX, sin_q: ca.SX, length_m: Scalars) -> tuple[ca.SX, ca.SX]:
    """(n,) x and y of each link's proximal joint, metres (the pivot first)."""
    return _shift_down(ca.cumsum(length_m * cos_q)), _shift_down(ca.cumsum(length_m * sin_q))


def _station_expressions(
    angles: ca.SX, station_s_m: np.ndarray, length_m: float, *, hub: bool = False
) -> ca.SX:
    """(2S,) positions of arc-length stations along the rigid chain, interleaved x, y.

    Station s lies on whip link j = min(floor(s / l), last) at distance s - j l
    from that link's proximal joint; the tip (s = L) is the end of the last
    link. With a ``hub`` (a driven model), link 0 has zero length and the whip's
    links are 1 .. N.
    """
    n_links = angles.numel()
    first = 1 if hub else 0
    cos_q, sin_q = ca.cos(angles), ca.sin(angles)
    joint_x, joint_y = _joint_positions(cos_q, sin_q, _link_lengths(n_links, length_m, hub=hub))
    whip = np.minimum(np.floor(station_s_m / length_m + 1e-12).astype(int), n_links - 1 - first)
    links = whip + first
    along = ca.DM(station_s_m - whip * length_m)
    index = [int(j) for j in links]
    station_x = joint_x[index] + along * cos_q[index]
    station_y = joint_y[index] + along * sin_q[index]
    return ca.vec(ca.horzcat(station_x, station_y).T)


def _energy_expressions(
    angles: ca.SX,
    rates: ca.SX,
    theta: ca.SX,
    stiffness: ca.SX,
    *,
    length_m: Scalars,
    mass_kg: Scalars,
    inertia_kg_m2: Scalars,
    gravity_m_s2: float,
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """Kinetic, gravitational and spring energy of the chain, joules."""
    half = 0.5 * length_m
    cos_q, sin_q = ca.cos(angles), ca.sin(angles)
    _, joint_y = _joint_positions(cos_q, sin_q, length_m)
    # A joint moves with the rates of all links before it.
    joint_vx = _shift_down(ca.cumsum(-length_m * rates * sin_q))
    joint_vy = _shift_down(ca.cumsum(length_m * rates * cos_q))
    centre_vx, centre_vy = joint_vx - half * rates * sin_q, joint_vy + half * rates * cos_q
    kinetic = 0.5 * ca.sum1(mass_kg * (centre_vx**2 + centre_vy**2)) + 0.5 * ca.sum1(inertia_kg_m2 * rates**2)
    gravity = gravity_m_s2 * ca.sum1(mass_kg * (joint_y + half * sin_q))
    spring = 0.5 * ca.sum1(stiffness * theta[1:] ** 2)
    return kinetic, gravity, spring


def _dae_function(
    n_links: int, stiffness: ca.SX, damping_c: ca.SX, p: ca.SX, u: ca.SX | None, geometry: dict
) -> ca.Function:
    """The Newton-Euler DAE as a Function of absolute states (:attr:`PrbmModel.dae`)."""
    x = ca.SX.sym("x", 2 * n_links)
    z = ca.SX.sym("z", ALGEBRAIC_PER_LINK * n_links - 2)
    q, w = x[:n_links], x[n_links:]
    alpha, residual = _newton_euler_residual(
        q, w, z, stiffness, damping_c, **geometry, base_acceleration=None if u is None else u[0]
    )
    inputs, names = ([x, z, p], ["x", "z", "p"]) if u is None else ([x, z, p, u], ["x", "z", "p", "u"])
    return ca.Function(
        "prbm_dae", inputs, [ca.densify(ca.vertcat(w, alpha)), ca.densify(residual)], names, ["ode", "alg"]
    )


def _joint_laws(spec: WhipSpec, order: int, damping: str, base: str, p: ca.SX) -> tuple[ca.SX, ca.SX]:
    """Each joint's stiffness (N m/rad) and damping (N m s/rad) for ``p = [log10 K_theta, damping_scale]``."""
    stiffness = 10 ** p[0] * spring_stiffness_n_m(spec, order, 1.0, base=base)
    if base == "driven":
        stiffness = stiffness * ca.DM(joint_weights(order, base))
    return stiffness, _damping_coefficient(spec, order, damping, stiffness, p[1], base=base)


def ode_newton_jacobian(model: PrbmModel) -> ca.Function:
    """The part of :attr:`PrbmModel.ode`'s Jacobian that makes a damped chain stiff, for BDF's Newton matrix.

    ``(x[2n], p[2]) -> J (2n, 2n)`` (a driven model: ``(x, p, u[1])``), the
    Jacobian of ``[theta_dot, theta_ddot]`` with the joint springs' and
    dampers' terms only: ``[[0, I], [M^-1 dtau/dtheta, M^-1 dtau/dtheta_dot]]``,
    M^-1 the inverse mass matrix in relative angles (the derivative of the
    accelerations by the joint torques, through the articulated-body
    algorithm's torque path alone). It leaves out gravity's and the
    velocity-product terms' derivatives and that of M^-1 by the angles.

    Why: BDF's Newton iteration needs only an approximate Jacobian (it
    converges to the same solution, and the error test does not use it), and
    the stiffness of a damped chain is in its springs and dampers: the terms
    left out are of the order of omega h and g h^2 / l against 1 in the
    Newton matrix I - h J. Measured at 19R and 29R, K_theta = 1, both damping laws: as
    many Newton iterations per step as with the exact Jacobian (1.1), the
    Jacobian 3x (19R) to 6x (29R) fewer operations.
    """
    spec, order, n_links = model.spec, model.order, model.n_links
    x, p = ca.SX.sym("x", 2 * n_links), ca.SX.sym("p", 2)
    u = ca.SX.sym("u", 1) if model.base == "driven" else None
    theta, theta_dot = x[:n_links], x[n_links:]
    stiffness, damping_c = _joint_laws(spec, order, model.damping, model.base, p)
    extra = ca.SX.sym("extra_torque", n_links)
    accelerations = _forward_dynamics(
        theta,
        theta_dot,
        stiffness,
        damping_c,
        **_geometry(spec, order, model.base),
        base_acceleration=None if u is None else u[0],
        extra_torque=extra,
    )
    # The accelerations are linear in the torques: the derivative holds no extra torque.
    inverse_mass = ca.densify(ca.jacobian(accelerations, extra))
    torque = _joint_torques(theta, theta_dot, stiffness, damping_c)
    lower = ca.horzcat(
        ca.mtimes(inverse_mass, ca.jacobian(torque, theta)),
        ca.mtimes(inverse_mass, ca.jacobian(torque, theta_dot)),
    )
    jacobian = ca.vertcat(ca.horzcat(ca.SX(n_links, n_links), ca.SX.eye(n_links)), ca.densify(lower))
    inputs, names = ([x, p], ["x", "p"]) if u is None else ([x, p, u], ["x", "p", "u"])
    return ca.Function("prbm_ode_newton_jacobian", inputs, [jacobian], names, ["jac"])


def _armature_inward_step() -> ca.Function:
    """One link of the inward pass of :func:`implicit_stage_update`'s solve (no velocities, no gravity).

    ``(ia[6], pa[3], torque, armature, rho[2], parent_ia[6], parent_pa[3]) -> (parent_ia[6],
    parent_pa[3], coefficients[5])``, as :func:`_inward_step` but for a joint with an armature (a
    diagonal term added to the mass matrix in relative angles): D = IA_00 + armature, so the
    articulated inertia passed on keeps a moment row and column. ``rho = (-r_y, r_x)``, r the lever
    of the joint from the parent's joint; the coefficients ``[U (3), 1 / D, u]`` as
    :func:`_outward_step` takes them.
    """
    ia, pa = ca.SX.sym("ia", 6), ca.SX.sym("pa", 3)
    torque, armature, rho = ca.SX.sym("torque"), ca.SX.sym("armature"), ca.SX.sym("rho", 2)
    parent_ia, parent_pa = ca.SX.sym("parent_ia", 6), ca.SX.sym("parent_pa", 3)
    column = ia[:3]  # U = IA s, s the joint's axis (the moment entry)
    inv_d = 1.0 / (ia[0] + armature)
    u_term = torque - pa[0]
    # Ia = IA - U U^T / D (entries 00, 01, 02, 11, 12, 22); pa' = pA + U u / D.
    reduced = ia - inv_d * ca.vertcat(
        column[0] * column, column[1] * column[1], column[1] * column[2], column[2] * column[2]
    )
    passed = pa + (u_term * inv_d) * column
    moment, force, block = reduced[0], reduced[1:3], reduced[3:]
    block_rho = ca.vertcat(block[0] * rho[0] + block[1] * rho[1], block[1] * rho[0] + block[2] * rho[1])
    # X^T Ia X with X = [[1, 0], [rho, I]]: [[a + 2 rho.b + rho^T B rho, (b + B rho)^T], [b + B rho, B]].
    new_ia = parent_ia + ca.vertcat(
        moment + 2.0 * ca.dot(rho, force) + ca.dot(rho, block_rho), force + block_rho, block
    )
    new_pa = parent_pa + ca.vertcat(passed[0] + ca.dot(rho, passed[1:]), passed[1:])
    coefficients = ca.vertcat(column, inv_d, u_term)
    return ca.Function(
        "armature_inward",
        [ia, pa, torque, armature, rho, parent_ia, parent_pa],
        [new_ia, new_pa, coefficients],
    )


def _armature_solve(
    cos_q: ca.SX,
    sin_q: ca.SX,
    torque: ca.SX,
    armature: ca.SX,
    extra_inertia: ca.SX,
    *,
    length_m: float,
    mass_kg: float,
    inertia_kg_m2: float,
) -> ca.SX:
    """(n,) ``(M + diag(armature) + C^T diag(extra_inertia) C)^-1 torque`` in O(n).

    M is the chain's mass matrix in relative angles at the absolute angles whose cosines and
    sines are given, C the (lower-triangular, all ones) map from relative to absolute angles.
    The articulated-body algorithm with no velocities and no gravity: a diagonal term in
    relative angles is a joint armature, one in absolute angles extra inertia of a link.
    """
    n_links = cos_q.numel()
    half = 0.5 * length_m
    ones = ca.SX.ones(n_links)
    rigid_ia = ca.horzcat(
        (inertia_kg_m2 + mass_kg * half**2) * ones + extra_inertia,
        -mass_kg * half * sin_q,
        mass_kg * half * cos_q,
        mass_kg * ones,
        ca.SX.zeros(n_links),
        mass_kg * ones,
    ).T
    rho = ca.horzcat(-length_m * sin_q, length_m * cos_q).T  # column j: rho of joint j + 1
    lever = ca.horzcat(length_m * cos_q, length_m * sin_q).T
    inward = _armature_inward_step()
    art_ia, art_pa = rigid_ia[:, n_links - 1], ca.SX.zeros(3)
    coefficients: list = [None] * n_links
    for j in range(n_links - 1, 0, -1):
        art_ia, art_pa, coefficients[j] = inward(
            art_ia, art_pa, torque[j], armature[j], rho[:, j - 1], rigid_ia[:, j - 1], ca.SX.zeros(3)
        )
    outward = _outward_step()
    accelerations = [(torque[0] - art_pa[0]) / (art_ia[0] + armature[0])]
    acc = ca.vertcat(accelerations[0], 0.0, 0.0)
    for j in range(1, n_links):
        joint_acc, acc = outward(acc, lever[:, j - 1], 0.0, coefficients[j])
        accelerations.append(joint_acc)
    return ca.vertcat(*accelerations)


def _torque_residual(
    q: ca.SX, w: ca.SX, alpha: ca.SX, geometry: dict
) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    """Joint torques (n,) the motion (q, w, alpha) needs, by Newton-Euler from the tip, N m.

    Absolute angles, rates and accelerations. Also returns cos q, sin q and the sums
    (n,) ``f_i + f_{i+1}`` of the forces (N, x and y) at each link's two joints, f_i that of
    link i - 1 on link i.
    """
    length_m, mass_kg = geometry["length_m"], geometry["mass_kg"]
    cos_q, sin_q = ca.cos(q), ca.sin(q)
    w2 = w**2
    t_x, t_y = -alpha * sin_q - w2 * cos_q, alpha * cos_q - w2 * sin_q
    a_x, a_y = _shift_down(ca.cumsum(length_m * t_x)), _shift_down(ca.cumsum(length_m * t_y))
    centre_x = a_x + 0.5 * length_m * t_x
    centre_y = a_y + 0.5 * length_m * t_y + geometry["gravity_m_s2"]
    # Newton from the tip: f_i = sum over links k >= i of m (a_centre,k + g y).
    f_x = mass_kg * ca.cumsum(centre_x[::-1])[::-1]
    f_y = mass_kg * ca.cumsum(centre_y[::-1])[::-1]
    both_x, both_y = f_x + _shift_up(f_x), f_y + _shift_up(f_y)
    # Euler about each centre: I alpha_i = tau_i - tau_{i+1} - (l/2) e_i x (f_i + f_{i+1}).
    moment = geometry["inertia_kg_m2"] * alpha + 0.5 * length_m * (cos_q * both_y - sin_q * both_x)
    return ca.cumsum(moment[::-1])[::-1], cos_q, sin_q, both_x, both_y


def implicit_stage_update(model: PrbmModel) -> ca.Function:
    """One simplified-Newton update of a stage of a diagonally implicit Runge-Kutta step.

    ``(theta_known[n], rate_known[n], accel[n], p[2], h_gamma) -> accel_next[n]`` for an undamped
    model with a free base, in relative angles (rad), rates (rad/s) and accelerations (rad/s^2).
    The stage's rates and angles are ``rate = rate_known + h_gamma accel`` and ``theta =
    theta_known + h_gamma rate`` (h the step, gamma the method's diagonal coefficient); the stage
    equation is that ``accel`` is the chain's acceleration there. One update is
    ``accel - J^-1 R(accel)``: R the joint torques the motion needs less the springs' (Newton-Euler
    from the tip, O(n)), J its derivative by accel with the terms that make the chain stiff,
    ``M + c K + c C^T G C``, c = h_gamma^2: M the mass matrix, K the springs (diagonal in relative
    angles), G each link's stiffness from the tension along it (diagonal in absolute angles, zero
    where a link is compressed). Both diagonals enter the articulated-body algorithm as an armature
    and as link inertia, so the update costs O(n) (:func:`_armature_solve`). It leaves out the
    derivatives by the rates and of M by the angles, which h_gamma makes small against J.

    Raises
    ------
    ModelError
        For a damped model or a driven base (their stage equations are not these).
    """
    if not model.is_undamped or model.base != "free":
        raise ModelError("implicit_stage_update: expected an undamped model with a free base")
    n_links, spec = model.n_links, model.spec
    geometry = _geometry(spec, model.order, model.base)
    theta_known, rate_known = ca.SX.sym("theta_known", n_links), ca.SX.sym("rate_known", n_links)
    accel, p, h_gamma = ca.SX.sym("accel", n_links), ca.SX.sym("p", 2), ca.SX.sym("h_gamma")
    stiffness = 10 ** p[0] * spring_stiffness_n_m(spec, model.order, 1.0)
    rate = rate_known + h_gamma * accel
    theta = theta_known + h_gamma * rate
    needed, cos_q, sin_q, both_x, both_y = _torque_residual(
        ca.cumsum(theta), ca.cumsum(rate), ca.cumsum(accel), geometry
    )
    residual = needed - _joint_torques(theta, rate, stiffness, ca.SX(0.0))
    c = h_gamma**2
    tension = ca.fmax(-0.5 * geometry["length_m"] * (cos_q * both_x + sin_q * both_y), 0.0)
    armature = ca.vertcat(0.0, c * stiffness * ca.SX.ones(n_links - 1))
    correction = _armature_solve(
        cos_q,
        sin_q,
        residual,
        armature,
        c * tension,
        length_m=geometry["length_m"],
        mass_kg=geometry["mass_kg"],
        inertia_kg_m2=geometry["inertia_kg_m2"],
    )
    return ca.Function(
        "prbm_stage_update",
        [theta_known, rate_known, accel, p, h_gamma],
        [accel - correction],
        ["theta_known", "rate_known", "accel", "p", "h_gamma"],
        ["accel_next"],
    )


def _checked_stations(spec: WhipSpec, station_s_m: np.ndarray | None) -> np.ndarray:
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
    return stations


def build_model(
    spec: WhipSpec,
    order: int,
    *,
    damping: str = "eq12",
    station_s_m: np.ndarray | None = None,
    base: str = "free",
) -> PrbmModel:
    """Build the N-R PRBM's equations of motion as CasADi Functions.

    Parameters
    ----------
    spec : WhipSpec
        Whip geometry and material.
    order : int
        N in 1..MAX_ORDER: N springs and N + 1 links.
    damping : str
        Damping law, a key of :data:`pipeline.config.DAMPING_LAWS`; the damping
        scale is a runtime parameter.
    station_s_m : (S,) array_like, optional
        Arc lengths, metres, of the stations to output; default the 11
        stations s_k = k L / 10.
    base : {"free", "driven"}
        A free pivot (the paper's), or a base link whose angular acceleration
        is the input ``u`` of :attr:`PrbmModel.ode` and :attr:`PrbmModel.dae`.

    Returns
    -------
    PrbmModel

    Raises
    ------
    ModelError
        For an order outside 1..MAX_ORDER, an unknown damping law or base, or
        stations outside [0, L].
    """
    _check_order(order)
    if damping not in DAMPING_LAWS:
        laws = ", ".join(repr(name) for name in DAMPING_LAWS)
        raise ModelError(f"damping: expected one of {laws}, got {damping!r}")
    if base not in BASES:
        raise ModelError(f"base: expected one of {', '.join(map(repr, BASES))}, got {base!r}")
    stations = _checked_stations(spec, station_s_m)
    n_links = order + 1
    hub = base == "driven"
    geometry = _geometry(spec, order, base)
    x = ca.SX.sym("x", 2 * n_links)
    p = ca.SX.sym("p", 2)
    theta, theta_dot = x[:n_links], x[n_links:]
    stiffness, damping_c = _joint_laws(spec, order, damping, base, p)
    u = ca.SX.sym("u", 1) if base == "driven" else None
    theta_ddot = _forward_dynamics(
        theta, theta_dot, stiffness, damping_c, **geometry, base_acceleration=None if u is None else u[0]
    )
    inputs, names = ([x, p], ["x", "p"]) if u is None else ([x, p, u], ["x", "p", "u"])
    ode = ca.Function("prbm_ode", inputs, [ca.vertcat(theta_dot, theta_ddot)], names, ["xdot"])

    angles, rates = ca.cumsum(theta), ca.cumsum(theta_dot)
    station_xy = _station_expressions(angles, stations, spec.length_m / whip_links(order, base), hub=hub)
    stations_fn = ca.Function("prbm_stations", [x], [station_xy], ["x"], ["xy"])
    energy_terms = _energy_expressions(angles, rates, theta, stiffness, **geometry)
    energy = ca.Function("prbm_energy", [x, p], [ca.vertcat(*energy_terms)], ["x", "p"], ["energy"])

    dae = _dae_function(n_links, stiffness, damping_c, p, u, geometry)
    return PrbmModel(
        spec=spec,
        order=order,
        damping=damping,
        station_s_m=stations,
        ode=ode,
        stations=stations_fn,
        energy=energy,
        dae=dae,
        base=base,
    )
