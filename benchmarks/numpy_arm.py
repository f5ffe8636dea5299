"""The closed loop written in plain numpy, as a user without gdsmc would: the baseline
right-hand side for scipy's solve_ivp in the benchmarks (PAPER.md §1-2, rotation "as
printed"; the same equations as gdsmc, typed in by hand)."""

import math

import numpy as np


def hand_jacobians(q):
    s1, s2, s3, t1, t2, _ = q
    c1, sn1, c12, sn12 = math.cos(t1), math.sin(t1), math.cos(t1 + t2), math.sin(t1 + t2)
    J1 = np.array([[0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]], dtype=float)
    J2 = np.array([[0, sn1, 0, s2 * c1, 0, 0], [1, c1, 0, -s2 * sn1, 0, 0]])
    J3 = np.array(
        [
            [0, sn1, sn12, s2 * c1 + s3 * c12, s3 * c12, 0],
            [1, c1, c12, -s2 * sn1 - s3 * sn12, -s3 * sn12, 0],
        ]
    )
    return J1, J2, J3


def hand_velocity_products(q, qd):
    """J̇_i q̇: the parts of each mass's acceleration quadratic in the velocities."""
    _, s2, s3, t1, t2, _ = q
    _, v2, v3, w1, w2, _ = qd
    a, w = t1 + t2, w1 + w2

    def bend(s, v, angle, rate):  # d²/dt² of s (sin, cos)(angle), velocity products only
        return np.array(
            [
                2 * v * rate * math.cos(angle) - s * rate**2 * math.sin(angle),
                -2 * v * rate * math.sin(angle) - s * rate**2 * math.cos(angle),
            ]
        )

    a2 = bend(s2, v2, t1, w1)
    return np.zeros(2), a2, a2 + bend(s3, v3, a, w)


class HandArm:
    """D(q), bias(q, q̇) and F_coeff(q) of PAPER.md §1 in numpy, rotation "as printed"."""

    def __init__(self, params):
        self.m, self.I = np.asarray(params.m), np.asarray(params.I)
        self.k, self.c = np.asarray(params.k), np.asarray(params.c)
        self.l, self.s0, self.g = float(params.l), np.asarray(params.s0), float(params.g)

    def mass_matrix(self, q):
        D = sum(mi * J.T @ J for mi, J in zip(self.m, hand_jacobians(q), strict=True))
        I = self.I
        D[3:, 3:] += np.diag([I[0] + I[1] + I[2], I[1] + I[2], I[2]])
        return D

    def _ext(self, x):
        return x[:3] + 0.5 * self.l * x[3:], x[:3] - 0.5 * self.l * x[3:]

    def bias(self, q, qd):
        m, k, c, l, g = self.m, self.k, self.c, self.l, self.g
        coriolis = sum(
            mi * J.T @ a
            for mi, J, a in zip(m, hand_jacobians(q), hand_velocity_products(q, qd), strict=True)
        )
        e1, e2 = self._ext(qd)
        damping = np.concatenate(
            [c[:, 0] * e1 + c[:, 1] * e2, 0.5 * l * (c[:, 0] * e1 - c[:, 1] * e2)]
        )
        x1, x2 = self._ext(q)
        x1, x2 = x1 - self.s0, x2 - self.s0
        sp, st = k[:, 0] * x1 + k[:, 1] * x2, 0.5 * l * (k[:, 0] * x1 - k[:, 1] * x2)
        s2, s3, t1, t2 = q[1], q[2], q[3], q[4]
        sn1, sn12 = math.sin(t1), math.sin(t1 + t2)
        gravity_springs = np.array(
            [
                -g * m.sum() + sp[0],
                -g * (m[1] + m[2]) * math.cos(t1) + sp[1],
                -g * m[2] * math.cos(t1 + t2) + sp[2],
                g * ((m[1] + m[2]) * s2 * sn1 + m[2] * s3 * sn12) + st[0],
                g * m[2] * s3 * sn12 + st[1],
                st[2],
            ]
        )
        return coriolis + damping + gravity_springs

    def input_matrix(self, q):
        h = 0.5 * self.l
        _, s2, _, t1, t2, _ = q
        c1, c2, c12, y = math.cos(t1), math.cos(t2), math.cos(t1 + t2), s2 * math.sin(t2)
        return np.array(
            [
                [1, 1, c1, c1, c12, c12],
                [0, 0, 1, 1, c2, c2],
                [0, 0, 0, 0, 1, 1],
                [h, -h, h, -h, h + y, -h + y],
                [0, 0, h, -h, h, -h],
                [0, 0, 0, 0, h, -h],
            ]
        )


def hand_closed_loop(plant, model, lam, K, phi, qf, disturbance=None):
    """PD-SMC tanh (PAPER.md §2) on a step to qf, y = (q, q̇, ∫e)."""

    def rhs(t, y):
        q, qd = y[:6], y[6:12]
        e = q - qf
        S = qd + lam * e
        u = model.mass_matrix(q) @ (-lam * qd) + model.bias(q, qd) - K * np.tanh(S / phi)
        F = np.linalg.solve(model.input_matrix(q), u)
        Q = plant.input_matrix(q) @ F + (0.0 if disturbance is None else disturbance(t))
        qdd = np.linalg.solve(plant.mass_matrix(q), Q - plant.bias(q, qd))
        return np.concatenate([qd, qdd, e])

    return rhs
