"""Closed-form model of a planar nR arm of uniform rods (the paper's section 4 plant).

Task coordinates (101): chi = (x, y, q1 + ... + qn) for n = 3. Used as the
nominal model (with scaled masses) and as the analytic reference the DART arm
is tested against. Joint i rotates about +z; gravity acts along -y.
"""
from __future__ import annotations

import numpy as np


class PlanarArmModel:
    def __init__(self, link_lengths_m, link_masses_kg, gravity_mps2: float = 9.81):
        self.l = np.asarray(link_lengths_m, dtype=float)
        self.m = np.asarray(link_masses_kg, dtype=float)
        self.g = float(gravity_mps2)
        self.n = len(self.l)
        self.inertia_zz = self.m * self.l**2 / 12.0  # uniform rod about its centre
        self.com = self.l / 2.0
        # lower-triangular ones: absolute angle a_i = sum_{k<=i} q_k
        self._tri = np.tril(np.ones((self.n, self.n)))

    # -- kinematics ---------------------------------------------------------
    def task_position(self, q) -> np.ndarray:
        a = np.cumsum(q)
        return np.array([np.dot(self.l, np.cos(a)), np.dot(self.l, np.sin(a)), a[-1]])

    def jacobian(self, q) -> np.ndarray:
        """J = d chi / d q (3 x n)."""
        a = np.cumsum(q)
        lc, ls = self.l * np.cos(a), self.l * np.sin(a)
        # d x / d q_k = -sum_{i>=k} l_i sin a_i
        jx = -np.cumsum(ls[::-1])[::-1]
        jy = np.cumsum(lc[::-1])[::-1]
        return np.vstack([jx, jy, np.ones(self.n)])

    def jacobian_dot(self, q, dq) -> np.ndarray:
        a = np.cumsum(q)
        da = np.cumsum(dq)
        lc, ls = self.l * np.cos(a) * da, self.l * np.sin(a) * da
        jdx = -np.cumsum(lc[::-1])[::-1]
        jdy = -np.cumsum(ls[::-1])[::-1]
        return np.vstack([jdx, jdy, np.zeros(self.n)])

    # -- dynamics -----------------------------------------------------------
    def _com_jacobians(self, q):
        """Linear Jacobians (2 x n) of each link's centre of mass, and absolute angles."""
        a = np.cumsum(q)
        c, s = np.cos(a), np.sin(a)
        jacs = []
        for i in range(self.n):
            jx = np.zeros(self.n)
            jy = np.zeros(self.n)
            for k in range(i + 1):
                # contribution of joint k to COM i: links k..i-1 fully, link i to its COM
                px = np.sum(self.l[k:i] * s[k:i]) + self.com[i] * s[i]
                py = np.sum(self.l[k:i] * c[k:i]) + self.com[i] * c[i]
                jx[k], jy[k] = -px, py
            jacs.append(np.vstack([jx, jy]))
        return jacs, a

    def mass_matrix(self, q) -> np.ndarray:
        jacs, _ = self._com_jacobians(q)
        M = np.zeros((self.n, self.n))
        for i, Jv in enumerate(jacs):
            Jw = self._tri[i]  # angular velocity of link i = sum_{k<=i} dq_k
            M += self.m[i] * Jv.T @ Jv + self.inertia_zz[i] * np.outer(Jw, Jw)
        return M

    def gravity_forces(self, q) -> np.ndarray:
        jacs, _ = self._com_jacobians(q)
        return sum(self.m[i] * self.g * Jv[1] for i, Jv in enumerate(jacs))

    def coriolis_forces(self, q, dq) -> np.ndarray:
        """C(q, dq) dq. For a planar arm the rotational part has no velocity
        product terms, so C dq = sum_i m_i Jv_i^T (dJv_i dq)."""
        a = np.cumsum(q)
        da = np.cumsum(dq)
        c, s = np.cos(a), np.sin(a)
        out = np.zeros(self.n)
        jacs, _ = self._com_jacobians(q)
        for i, Jv in enumerate(jacs):
            # COM acceleration with ddq = 0: sum over segments of -r w^2 (centripetal)
            r = np.append(self.l[:i], self.com[i])
            ax = -np.sum(r * c[: i + 1] * da[: i + 1] ** 2)
            ay = -np.sum(r * s[: i + 1] * da[: i + 1] ** 2)
            out += self.m[i] * Jv.T @ np.array([ax, ay])
        return out
