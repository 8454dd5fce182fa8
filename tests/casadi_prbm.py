"""A second, independent CasADi implementation of the N-R PRBM, as a speed baseline.

Written from the Newton-Euler equations in *absolute* link angles and
sharing no code with ``pipeline.prbm`` (whose ODE is an articulated-body
recursion in relative angles): the forward dynamics eliminate the joint
forces from the tip inwards, expressing the force that link i's parent
exerts on it at the proximal joint P_i as F_i = A_i a_i + b_i (a_i the
acceleration of P_i, A_i a symmetric 2x2 "articulated mass"), then
accelerate outwards from the fixed pivot. O(N) per evaluation, one CVODES
integrator with CasADi's default options (BDF, Newton, its default linear
solver), at the tolerances asked for.

Per link (length l, mass m, centroidal inertia I, axis e = (cos q, sin q),
normal n = (-sin q, cos q), joint torque tau_i on link i from its parent):

    m (a_i + l/2 (alpha_i n - w_i^2 e)) = F_i - F_{i+1} - m g y
    I alpha_i = tau_i - tau_{i+1} - l/2 n . (F_i + F_{i+1})
    a_{i+1} = a_i + l (alpha_i n - w_i^2 e),   a_0 = 0,   F_{N+1} = 0
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


class CasadiPrbm:
    """The PRBM of the paper with Tab. 1 defaults, integrated by CVODES in absolute angles."""

    def __init__(
        self,
        order: int,
        *,
        damping: str = "eq12",
        length_m: float = 1.0,
        radius_m: float = 0.005,
        mass_kg: float = 0.15,
        youngs_modulus_pa: float = 0.0229e9,
        gravity_m_s2: float = 9.81,
    ) -> None:
        self.n = order + 1
        self.link_m = length_m / self.n
        self.mass = mass_kg / self.n
        self.inertia = self.mass * radius_m**2 / 4 + self.mass * self.link_m**2 / 12
        self.stiffness_per_k_theta = youngs_modulus_pa * math.pi * radius_m**4 / 4 * self.n / length_m
        self.loss = 0.04 / (youngs_modulus_pa / 1e9)
        self.damping = damping
        self.g = gravity_m_s2

    def _joint_damping(self, stiffness: ca.SX, scale: ca.SX) -> ca.SX:
        if self.damping == "off":
            return ca.SX(0.0)
        partner = self.mass if self.damping == "eq12" else self.inertia
        return scale * self.loss * ca.sqrt(stiffness * partner)

    def rhs(self) -> ca.Function:
        """``(x = [q, w], p = [log10 K_theta, damping_scale]) -> xdot`` in absolute angles."""
        n, length, m, g = self.n, self.link_m, self.mass, self.g
        x, p = ca.SX.sym("x", 2 * n), ca.SX.sym("p", 2)
        q, w = [x[i] for i in range(n)], [x[n + i] for i in range(n)]
        stiffness = 10 ** p[0] * self.stiffness_per_k_theta
        c = self._joint_damping(stiffness, p[1])
        tau = [0] + [-stiffness * (q[i] - q[i - 1]) - c * (w[i] - w[i - 1]) for i in range(1, n)] + [0]
        e = [(ca.cos(v), ca.sin(v)) for v in q]
        normal = [(-s, co) for co, s in e]
        mass_a, bias = [[0, 0, 0]] * (n + 1), [[0, 0]] * (n + 1)  # A (xx, xy, yy) and b of F_i
        pivot: list = [None] * n  # per link: (D, k, h), alpha = (k - h . a) / D
        for i in range(n - 1, -1, -1):
            (ex, ey), (nx, ny) = e[i], normal[i]
            axx, axy, ayy = mass_a[i + 1]
            bx, by = bias[i + 1]
            an = (axx * nx + axy * ny, axy * nx + ayy * ny)
            ae = (axx * ex + axy * ey, axy * ex + ayy * ey)
            hx, hy = 0.5 * length * m * nx + length * an[0], 0.5 * length * m * ny + length * an[1]
            w2 = w[i] ** 2
            d = self.inertia + m * length * length / 4 + length * length * (nx * an[0] + ny * an[1])
            k = (
                tau[i]
                - tau[i + 1]
                - 0.5 * length * m * g * ex
                - length * (nx * (bx - length * w2 * ae[0]) + ny * (by - length * w2 * ae[1]))
            )
            pivot[i] = (d, k, (hx, hy))
            mass_a[i] = [m + axx - hx * hx / d, axy - hx * hy / d, m + ayy - hy * hy / d]
            bias[i] = [
                k / d * hx - w2 * (0.5 * m * length * ex + length * ae[0]) + bx,
                k / d * hy - w2 * (0.5 * m * length * ey + length * ae[1]) + by + m * g,
            ]
        a_x, a_y, alpha = 0, 0, []
        for i in range(n):
            d, k, (hx, hy) = pivot[i]
            alpha.append((k - hx * a_x - hy * a_y) / d)
            (ex, ey), (nx, ny) = e[i], normal[i]
            a_x = a_x + length * (alpha[i] * nx - w[i] ** 2 * ex)
            a_y = a_y + length * (alpha[i] * ny - w[i] ** 2 * ey)
        return ca.Function("independent_rhs", [x, p], [ca.vertcat(*w, *alpha)])

    def integrator(
        self, t_s: np.ndarray, *, rtol: float, atol: float, max_num_steps: int = 100_000
    ) -> ca.Function:
        """CVODES with its default options (except tolerances and step budget), outputs at ``t_s``."""
        f = self.rhs()
        x, p = ca.SX.sym("x", 2 * self.n), ca.SX.sym("p", 2)
        options = {"reltol": rtol, "abstol": atol, "max_num_steps": max_num_steps}
        return ca.integrator(
            "independent", "cvodes", {"x": x, "p": p, "ode": f(x, p)}, 0.0, list(t_s), options
        )

    def stations(self, q: np.ndarray, s_m: np.ndarray) -> np.ndarray:
        """(S, 2) positions of arc-length stations for absolute angles q (n,)."""
        joints = np.vstack([[0.0, 0.0], np.cumsum(self.link_m * np.c_[np.cos(q), np.sin(q)], axis=0)])
        link = np.minimum((np.asarray(s_m) / self.link_m + 1e-12).astype(int), self.n - 1)
        along = np.asarray(s_m) - link * self.link_m
        return joints[link] + along[:, None] * np.c_[np.cos(q[link]), np.sin(q[link])]
