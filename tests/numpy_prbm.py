"""An independent plain numpy/scipy implementation of the N-R PRBM.

Written from the Lagrangian in *absolute* link angles with an explicit mass
matrix (O(N^2) to build, O(N^3) to solve), sharing no code with
``pipeline.prbm``'s articulated-body recursion in relative angles. The tests
compare the two; the simulator benchmark uses it as its scipy baseline.

For N + 1 uniform links (length l, mass m_i, centroidal inertia I_C) with
lever c_ik = l if i < k, l / 2 if i == k, 0 otherwise:

    M_ij = I_C delta_ij + C_ij cos(q_i - q_j),   C_ij = m_i sum_k c_ik c_jk
    M qdd + C_ij sin(q_i - q_j) w_j^2 + dV/dq + dR/dw = 0
    V = sum_k m_i g y_k + K/2 sum (q_j - q_{j-1})^2,  R = c/2 sum (w_j - w_{j-1})^2
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp


class NumpyPrbm:
    """The PRBM of the paper with Tab. 1 defaults, in absolute angles."""

    def __init__(
        self,
        order: int,
        k_theta: float,
        *,
        damping_scale: float = 0.0,
        length_m: float = 1.0,
        radius_m: float = 0.005,
        mass_kg: float = 0.15,
        youngs_modulus_pa: float = 0.0229e9,
        gravity_m_s2: float = 9.81,
    ) -> None:
        n = order + 1
        self.n = n
        self.link_m = length_m / n
        self.mass_kg = mass_kg / n
        self.inertia = self.mass_kg * radius_m**2 / 4 + self.mass_kg * self.link_m**2 / 12
        flexural = youngs_modulus_pa * math.pi * radius_m**4 / 4
        self.stiffness = k_theta * flexural * n / length_m
        loss = 0.04 / (youngs_modulus_pa / 1e9)
        self.damping = damping_scale * loss * math.sqrt(self.stiffness * self.mass_kg)
        self.g = gravity_m_s2
        index = np.arange(n)
        lever = np.where(index[:, None] < index[None, :], self.link_m, 0.0)
        lever[index, index] = self.link_m / 2
        self.lever = lever  # lever[i, k]
        self.coupling = self.mass_kg * lever @ lever.T
        self.gravity_lever = self.mass_kg * lever.sum(axis=1)
        diff = np.zeros((n - 1, n))
        diff[index[:-1], index[:-1]] = -1
        diff[index[:-1], index[1:]] = 1
        self.laplacian = diff.T @ diff

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return self.inertia * np.eye(self.n) + self.coupling * np.cos(q[:, None] - q[None, :])

    def rhs(self, _t: float, y: np.ndarray) -> np.ndarray:
        q, w = y[: self.n], y[self.n :]
        coriolis = (self.coupling * np.sin(q[:, None] - q[None, :])) @ (w**2)
        forces = (
            coriolis
            + self.g * np.cos(q) * self.gravity_lever
            + self.stiffness * self.laplacian @ q
            + self.damping * self.laplacian @ w
        )
        return np.concatenate([w, np.linalg.solve(self.mass_matrix(q), -forces)])

    def energy(self, q: np.ndarray, w: np.ndarray) -> tuple[float, float, float]:
        """Kinetic, gravity and spring energy (J) of one state."""
        kinetic = 0.5 * w @ self.mass_matrix(q) @ w
        gravity = self.g * float(np.sin(q) @ self.gravity_lever)
        spring = 0.5 * self.stiffness * float(q @ self.laplacian @ q)
        return float(kinetic), gravity, spring

    def potential_gradient(self, q: np.ndarray) -> np.ndarray:
        return self.g * np.cos(q) * self.gravity_lever + self.stiffness * self.laplacian @ q

    def potential(self, q: np.ndarray) -> float:
        return self.g * float(np.sin(q) @ self.gravity_lever) + 0.5 * self.stiffness * float(
            q @ self.laplacian @ q
        )

    def stations(self, q: np.ndarray, s_m: np.ndarray) -> np.ndarray:
        """(S, 2) positions of arc-length stations for absolute angles q."""
        joints = np.concatenate([[[0.0, 0.0]], np.cumsum(self.link_m * np.c_[np.cos(q), np.sin(q)], axis=0)])
        link = np.minimum((np.asarray(s_m) / self.link_m + 1e-12).astype(int), self.n - 1)
        along = np.asarray(s_m) - link * self.link_m
        return joints[link] + along[:, None] * np.c_[np.cos(q[link]), np.sin(q[link])]

    def simulate(
        self,
        t_s: np.ndarray,
        q0: np.ndarray | None = None,
        w0: np.ndarray | None = None,
        *,
        rtol: float = 1e-10,
        atol: float = 1e-10,
        method: str = "DOP853",
    ) -> np.ndarray:
        """Absolute states (T, 2n) at ``t_s`` from (q0, w0), default horizontal at rest."""
        q0 = np.zeros(self.n) if q0 is None else q0
        w0 = np.zeros(self.n) if w0 is None else w0
        solution = solve_ivp(
            self.rhs,
            (0.0, float(t_s[-1])),
            np.concatenate([q0, w0]),
            method=method,
            t_eval=t_s,
            rtol=rtol,
            atol=atol,
        )
        if not solution.success:
            raise RuntimeError(solution.message)
        return solution.y.T
