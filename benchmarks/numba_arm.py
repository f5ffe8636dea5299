"""The numba-RK4 baseline of benchmarks/run.py, "the compiled limit": the closed loop of
numpy_arm.py (PD-SMC with a tanh boundary layer on a step, y = (q, q̇, ∫e)), compiled with numba
and integrated by classical fixed-step RK4, the control law evaluated in every stage
(continuous time, no sample-and-hold); `rk4_many` is the single-core Monte-Carlo loop.

    python benchmarks/numba_arm.py      (checks, accuracy table and timings; ~2 min)

Parameters travel as `pack(params)` = (m (3,), I (3,), k (3, 2), c (3, 2), s0 (3,), l, g).
The right-hand side uses closed forms of D(q) (a 5x5 block plus I3), of the bias and of
F_coeff⁻¹ (pair sums and differences), and a loop Cholesky of the 5x5 block into a preallocated
workspace: ~420 ns per call (CPU time, one core of this machine), ~820 ns with np.linalg.solve
in its place (allocation and LAPACK dispatch cost more than a 6x6 solve). It agrees with
numpy_arm to ~4e-15 relative.

Found (10 s step, max |q diff| on a 10 ms grid against scipy Radau at rtol 1e-10, atol 1e-12;
LSODA at those tolerances gives the same numbers but took 456 s and 2.5 M RHS calls):
- Trial gains (λ = 5, K = 50, 50, 50, 1, 1, 1, φ = 0.2): the eigenvalue at the target is
  -20000/s (θ3's gain K/φ over I3), so RK4 at 1 ms (hλ = -20, limit -2.78) is wrong: θ3 freezes
  0.059 rad off target with S3 = -4.8 φ, a spurious fixed point of the RK4 map (tanh flips sign
  between the stages of every step and the increments cancel). 0.5 ms freezes likewise (0.025
  rad); 0.25 ms settles into a period-4 cycle of θ̇3 about a 0.012 rad offset. dt = 1.25e-4
  (hλ = -2.5) is stable and accurate (4e-8); 1e-4 gives 6e-7, made in the first 10 ms (h|λ| of
  2 to 2.5 is outside RK4's asymptotic range, so the error is not monotone in dt there).
- Paper gains (K = 20, 20, 20, 0.5, 0.2, 0.1; eigenvalue -2000/s): 1 ms is stable, 6e-6;
  5e-4 gives 3e-7.
- With run.py's noise (Ts = 5 ms) each jump excites the stiff mode: < 1e-6 needs dt = 5e-5
  (trial) or 1e-4 (paper); 1 ms is off by 5e-2 and 4e-3 in θ3.
- Noise at a stage time: d(t) is right-continuous, but the last stage of a step that ends on a
  jump must see the left limit (`within=True`, the default: each step sees the sample of its
  own interval, as gdsmc's solver does); taking d(t0 + dt) literally (`within=False`) makes RK4
  first order with noise (1.6e-5 at 1.25e-4, 1.3e-6 at 1e-5, against 4.5e-6 and 5e-11).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = {"cache": False, "fastmath": False}
_INLINE = {**_JIT, "inline": "always"}  # numba-IR inlining: ~20 % off the RHS


def pack(params):
    """An `ArmParams` (m, I, k, c, l, s0, g) as the tuple the numba functions take."""

    def f(x, shape):
        return np.ascontiguousarray(np.asarray(x, dtype=np.float64).reshape(shape))

    return (
        f(params.m, 3),
        f(params.I, 3),
        f(params.k, (3, 2)),
        f(params.c, (3, 2)),
        f(params.s0, 3),
        float(params.l),
        float(params.g),
    )


def pack_many(params_list):
    """Several `ArmParams`, each field stacked on a leading sample axis (for `rk4_many`)."""
    packs = [pack(p) for p in params_list]
    return tuple(np.ascontiguousarray(np.stack([p[i] for p in packs])) for i in range(7))


@numba.njit(**_INLINE)
def _mass(q, trig, m, I, D):
    """D(q) of numpy_arm.HandArm.mass_matrix, in closed form (row/column 5 is I3 alone)."""
    s2, s3 = q[1], q[2]
    c1, sn1, c2, sn2, c12, sn12 = trig
    m23 = m[1] + m[2]
    D[:, :] = 0.0
    D[0, 0] = m[0] + m23
    D[0, 1] = m23 * c1
    D[0, 2] = m[2] * c12
    D[0, 3] = -m23 * s2 * sn1 - m[2] * s3 * sn12
    D[0, 4] = -m[2] * s3 * sn12
    D[1, 1] = m23
    D[1, 2] = m[2] * c2
    D[1, 3] = -m[2] * s3 * sn2
    D[1, 4] = -m[2] * s3 * sn2
    D[2, 2] = m[2]
    D[2, 3] = m[2] * s2 * sn2
    D[3, 3] = m23 * s2 * s2 + m[2] * (s3 * s3 + 2 * s2 * s3 * c2) + I[0] + I[1] + I[2]
    D[3, 4] = m[2] * (s3 * s3 + s2 * s3 * c2)
    D[4, 4] = m[2] * s3 * s3 + I[1] + I[2]
    D[5, 5] = I[2]
    for i in range(6):
        for j in range(i):
            D[i, j] = D[j, i]


@numba.njit(**_INLINE)
def _bias(q, qd, trig, m, k, c, s0, l, g, b):
    """bias(q, q̇) of numpy_arm.HandArm.bias: Coriolis/centrifugal, dampers, gravity, springs."""
    s2, s3 = q[1], q[2]
    v2, v3, w1 = qd[1], qd[2], qd[3]
    c1, sn1, _, _, c12, sn12 = trig
    w = w1 + qd[4]
    # velocity products J̇_i q̇ of masses 2 and 3 (x, y)
    a2x = 2 * v2 * w1 * c1 - s2 * w1 * w1 * sn1
    a2y = -2 * v2 * w1 * sn1 - s2 * w1 * w1 * c1
    a3x = a2x + 2 * v3 * w * c12 - s3 * w * w * sn12
    a3y = a2y - 2 * v3 * w * sn12 - s3 * w * w * c12
    m1, m2 = m[1], m[2]
    b[0] = m1 * a2y + m2 * a3y
    b[1] = m1 * (sn1 * a2x + c1 * a2y) + m2 * (sn1 * a3x + c1 * a3y)
    b[2] = m2 * (sn12 * a3x + c12 * a3y)
    b[3] = m1 * s2 * (c1 * a2x - sn1 * a2y) + m2 * (
        (s2 * c1 + s3 * c12) * a3x - (s2 * sn1 + s3 * sn12) * a3y
    )
    b[4] = m2 * s3 * (c12 * a3x - sn12 * a3y)
    b[5] = 0.0
    h = 0.5 * l
    for i in range(3):
        e1, e2 = qd[i] + h * qd[3 + i], qd[i] - h * qd[3 + i]
        x1, x2 = q[i] + h * q[3 + i] - s0[i], q[i] - h * q[3 + i] - s0[i]
        b[i] += c[i, 0] * e1 + c[i, 1] * e2 + k[i, 0] * x1 + k[i, 1] * x2
        b[3 + i] += h * (c[i, 0] * e1 - c[i, 1] * e2 + k[i, 0] * x1 - k[i, 1] * x2)
    b[0] -= g * (m[0] + m1 + m2)
    b[1] -= g * (m1 + m2) * c1
    b[2] -= g * m2 * c12
    b[3] += g * ((m1 + m2) * s2 * sn1 + m2 * s3 * sn12)
    b[4] += g * m2 * s3 * sn12


@numba.njit(**_JIT)
def _solve_mass(D, x, inv):
    """x ← D⁻¹ x for the SPD D of `_mass`: Cholesky of its 5x5 block in place (lower
    triangle; the reciprocal diagonal in inv, so 5 divisions), and x[5] / D[5, 5]."""
    n = 5
    for j in range(n):
        s = D[j, j]
        for p in range(j):
            s -= D[j, p] * D[j, p]
        inv[j] = 1.0 / math.sqrt(s)
        for i in range(j + 1, n):
            s = D[i, j]
            for p in range(j):
                s -= D[i, p] * D[j, p]
            D[i, j] = s * inv[j]
    for i in range(n):
        s = x[i]
        for p in range(i):
            s -= D[i, p] * x[p]
        x[i] = s * inv[i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for p in range(i + 1, n):
            s -= D[p, i] * x[p]
        x[i] = s * inv[i]
    x[5] /= D[5, 5]


@numba.njit(**_JIT)
def _rhs(y, plant, model, lam, K, phi, qf, d, out, w):
    """out ← ẏ(y) with the disturbance d (6,) on the generalized forces; w: (15, 6) workspace."""
    q, qd = y[:6], y[6:12]
    D, b, u = w[:6], w[12], w[13]
    t1, t2 = q[3], q[4]
    a = t1 + t2
    trig = (math.cos(t1), math.sin(t1), math.cos(t2), math.sin(t2), math.cos(a), math.sin(a))
    c1, _, c2, sn2, c12, _ = trig
    # the SMC law on the controller's model: u = D(q)(-λ q̇) + bias(q, q̇) - K tanh(S / φ)
    mm, Im, km, cm, s0m, lm, gm = model
    _mass(q, trig, mm, Im, D)
    _bias(q, qd, trig, mm, km, cm, s0m, lm, gm, b)
    for i in range(6):
        s = b[i] - K[i] * math.tanh((qd[i] + lam[i] * (q[i] - qf[i])) / phi)
        for j in range(6):
            s -= D[i, j] * lam[j] * qd[j]
        u[i] = s
    # F = F_coeff_model(q)⁻¹ u, in pair sums P and differences M (rows 2, 5 first)
    hm, y2 = 0.5 * lm, q[1] * sn2
    P2 = u[2]
    P1 = u[1] - c2 * P2
    P0 = u[0] - c1 * P1 - c12 * P2
    M2 = u[5] / hm
    M1 = u[4] / hm - M2
    M0 = (u[3] - y2 * P2) / hm - M1 - M2
    F0, F1, F2, F3 = 0.5 * (P0 + M0), 0.5 * (P0 - M0), 0.5 * (P1 + M1), 0.5 * (P1 - M1)
    F4, F5 = 0.5 * (P2 + M2), 0.5 * (P2 - M2)
    # Q = F_coeff_plant(q) F + d(t), then q̈ = D_plant(q)⁻¹ (Q - bias_plant)
    mp, Ip, kp, cp, s0p, lp, gp = plant
    _mass(q, trig, mp, Ip, D)
    _bias(q, qd, trig, mp, kp, cp, s0p, lp, gp, b)
    hp = 0.5 * lp
    Q = out[6:12]
    Q[0] = F0 + F1 + c1 * (F2 + F3) + c12 * (F4 + F5)
    Q[1] = F2 + F3 + c2 * (F4 + F5)
    Q[2] = F4 + F5
    Q[3] = hp * (F0 - F1 + F2 - F3) + (hp + y2) * F4 + (y2 - hp) * F5
    Q[4] = hp * (F2 - F3 + F4 - F5)
    Q[5] = hp * (F4 - F5)
    for i in range(6):
        Q[i] += d[i] - b[i]
    _solve_mass(D, Q, w[14])
    for i in range(6):
        out[i] = qd[i]
        out[12 + i] = q[i] - qf[i]


@numba.njit(**_JIT)
def _row(t, noise_dt, n_rows, left):
    """The table row of d(t), right-continuous (the sample k with k Ts ≤ t < (k+1) Ts), or of
    the left limit d(t⁻) if left; clamped to the table, so a (1, 6) zero table is no noise."""
    x = t / noise_dt
    r = math.ceil(x - 1e-9) - 1 if left else int(x + 1e-9)
    return min(max(r, 0), n_rows - 1)


@numba.njit(**_JIT)
def rhs(t, y, plant, model, lam, K, phi, qf, noise_table, noise_dt):
    """ẏ(t, y), allocating, d(t) = noise_table[int(t / noise_dt + 1e-9)]: the same closed loop
    as numpy_arm.hand_closed_loop with run.py's noise table."""
    out = np.empty(18)
    d = noise_table[_row(t, noise_dt, noise_table.shape[0], False)]
    _rhs(y, plant, model, lam, K, phi, qf, d, out, np.empty((15, 6)))
    return out


@numba.njit(**_JIT)
def _step(y, t0, dt, plant, model, lam, K, phi, qf, table, noise_dt, within, k, w):
    """One classical RK4 step of y in place from t0; k is an (5, 18) workspace. Stage c sees
    d(t0 + c dt); with `within`, the last stage sees the left limit d((t0 + dt)⁻): the step
    then uses d on [t0, t0 + dt) only, the sample of its own interval when dt divides Ts."""
    k1, k2, k3, k4, z = k[0], k[1], k[2], k[3], k[4]
    n = table.shape[0]
    d0 = table[_row(t0, noise_dt, n, False)]
    dh = table[_row(t0 + 0.5 * dt, noise_dt, n, False)]
    d1 = table[_row(t0 + dt, noise_dt, n, within)]
    _rhs(y, plant, model, lam, K, phi, qf, d0, k1, w)
    for j in range(18):
        z[j] = y[j] + 0.5 * dt * k1[j]
    _rhs(z, plant, model, lam, K, phi, qf, dh, k2, w)
    for j in range(18):
        z[j] = y[j] + 0.5 * dt * k2[j]
    _rhs(z, plant, model, lam, K, phi, qf, dh, k3, w)
    for j in range(18):
        z[j] = y[j] + dt * k3[j]
    _rhs(z, plant, model, lam, K, phi, qf, d1, k4, w)
    for j in range(18):
        y[j] += dt / 6 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j])


@numba.njit(**_JIT)
def rk4(
    plant, model, lam, K, phi, qf, y0, dt, n_steps, noise_table, noise_dt, save_every, within=True
):
    """(n_steps // save_every + 1, 18) states at t = 0, save_every dt, ...; RK4 step i
    starts at t0 = i dt. No noise: noise_table = np.zeros((1, 6)) (any noise_dt). within=False:
    d(t) right-continuous at every stage, so a step ending on a jump sees the next sample in
    its last stage (RK4 then converges at first order only; see the module docstring)."""
    out = np.empty((n_steps // save_every + 1, 18))
    y = y0.copy()
    out[0] = y
    k, w = np.empty((5, 18)), np.empty((15, 6))
    for i in range(n_steps):
        _step(y, i * dt, dt, plant, model, lam, K, phi, qf, noise_table, noise_dt, within, k, w)
        if (i + 1) % save_every == 0:
            out[(i + 1) // save_every] = y
    return out


@numba.njit(**_JIT)
def rk4_many(
    plants, model, lam, K, phi, qf, y0, dt, n_steps, noise_tables, noise_dt, save_every, within=True
):
    """A single-core loop over samples: plants = `pack_many(...)` (fields on a leading sample
    axis), noise_tables (n, rows, 6). Returns (final states (n, 18), RMS of e = q - qf over
    the six joints and the saved times t = 0, save_every dt, ... (n,), like gdsmc's rms_error)."""
    n = noise_tables.shape[0]
    finals, rms = np.empty((n, 18)), np.empty(n)
    k, w = np.empty((5, 18)), np.empty((15, 6))
    for s in range(n):
        plant = (
            plants[0][s],
            plants[1][s],
            plants[2][s],
            plants[3][s],
            plants[4][s],
            plants[5][s],
            plants[6][s],
        )
        table = noise_tables[s]
        y = y0.copy()
        acc, count = 0.0, 0
        for i in range(n_steps + 1):
            if i % save_every == 0:
                for j in range(6):
                    acc += (y[j] - qf[j]) ** 2
                count += 6
            if i < n_steps:
                _step(y, i * dt, dt, plant, model, lam, K, phi, qf, table, noise_dt, within, k, w)
        finals[s] = y
        rms[s] = math.sqrt(acc / count)
    return finals, rms


def main():
    import pathlib
    import statistics
    import sys
    import time

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from scipy.integrate import solve_ivp

    sys.path.insert(0, str(pathlib.Path(__file__).parent))
    import numpy_arm

    import gdsmc

    T1, PHI = 10.0, 0.2
    LAM = np.full(6, 5.0)
    GAINS = {
        "trial": np.array([50.0, 50, 50, 1, 1, 1]),
        "paper": np.array([20.0, 20, 20, 0.5, 0.2, 0.1]),
    }
    K = GAINS["trial"]
    arm = gdsmc.ContinuumArm()
    ref = gdsmc.default_step(arm)
    q0, qf = np.asarray(ref.q0), np.asarray(ref.qf)
    y0 = np.concatenate([q0, np.zeros(12)])
    ctrl = gdsmc.SlidingModeController(jnp.full(6, 5.0), jnp.asarray(K), PHI)
    noise = gdsmc.relative_noise(arm, ctrl, ref, T1, key=jax.random.key(1))
    Ts = noise.sample_time
    table = np.asarray(jax.vmap(noise)(Ts * (np.arange(int(T1 / Ts) + 2) + 0.5)))
    zero = np.zeros((1, 6))
    nominal = pack(arm.params)

    def median_s(fn, reps=5):
        """Medians of wall and of this thread's CPU seconds (the machine may be shared)."""
        fn()
        wall, cpu = [], []
        for _ in range(reps):
            t, c = time.perf_counter(), time.thread_time()
            fn()
            wall.append(time.perf_counter() - t)
            cpu.append(time.thread_time() - c)
        return statistics.median(wall), statistics.median(cpu)

    # 1. RHS against numpy_arm at random states and times, with and without noise
    p = arm.params
    other = p.perturbed(jax.random.key(3), 0.2)
    other = gdsmc.ArmParams(other.m, other.I, other.k, other.c, 0.11, other.s0, other.g)
    rng = np.random.default_rng(0)
    print("RHS against numpy_arm.hand_closed_loop (20 random states; max |diff| / max |ref|):")
    for name, plant_p in (("model = plant", p), ("plant perturbed, l = 0.11", other)):
        for tab in (zero, table):
            hp, hm = numpy_arm.HandArm(plant_p), numpy_arm.HandArm(p)
            d = None if tab is zero else (lambda t: table[int(t / Ts + 1e-9)])
            f = numpy_arm.hand_closed_loop(hp, hm, LAM, K, PHI, qf, d)
            worst = 0.0
            for _ in range(20):
                y = np.concatenate(
                    [q0 + rng.normal(0, 0.1, 6), rng.normal(0, 1, 6), rng.normal(0, 0.1, 6)]
                )
                t = rng.uniform(0, T1)
                a = rhs(t, y, pack(plant_p), nominal, LAM, K, PHI, qf, tab, Ts)
                r = f(t, y)
                worst = max(worst, np.abs(a - r).max() / np.abs(r).max())
            print(f"  {name:<27} noise={tab is table!s:<5}  {worst:.1e}")

    # 2. accuracy: max |q diff| on a 10 ms grid over the 10 s step, against a tight reference
    dts = (1e-3, 5e-4, 2.5e-4, 1.25e-4, 1e-4, 5e-5, 1e-5)
    grid = np.linspace(0, T1, 1001)
    hand = numpy_arm.HandArm(p)

    def q_rk4(Kg, dt, tab, within=True):
        n, every = round(T1 / dt), round(0.01 / dt)
        return rk4(nominal, nominal, LAM, Kg, PHI, qf, y0, dt, n, tab, Ts, every, within)[:, :6]

    print("\nreferences: noise-free, scipy Radau (rtol 1e-10, atol 1e-12) on numpy_arm's RHS;")
    print("noisy, RK4 at dt = 5e-6 (its convergence below says how good that is)")
    cases = {}  # column: (gains, noise table, within, reference q on the grid)
    for gname, Kg in GAINS.items():
        f = numpy_arm.hand_closed_loop(hand, hand, LAM, Kg, PHI, qf)
        t = time.perf_counter()
        sol = solve_ivp(f, (0, T1), y0, method="Radau", rtol=1e-10, atol=1e-12, t_eval=grid)
        print(
            f"  Radau, {gname} gains: {time.perf_counter() - t:.1f} s, {sol.nfev} RHS calls, "
            f"success={sol.success}"
        )
        cases[gname] = (Kg, zero, True, sol.y[:6].T)
        cases[f"{gname} noisy"] = (Kg, table, True, q_rk4(Kg, 5e-6, table))
    cases["trial noisy, within=False"] = (K, table, False, cases["trial noisy"][3])
    print("\nmax |q diff| (rad or m) against the reference; K: trial (50, 50, 50, 1, 1, 1), paper")
    print("(20, 20, 20, 0.5, 0.2, 0.1); within=False: d(t) right-continuous at every stage")
    print(f"  {'dt':>8}" + "".join(f"{name:>27}" for name in cases))
    accurate = {}
    for dt in dts:
        row = f"  {dt:8.3g}"
        for name, (Kg, tab, within, q_ref) in cases.items():
            err = np.abs(q_rk4(Kg, dt, tab, within) - q_ref).max()
            row += f"{err:27.2e}"
            if err < 1e-6:
                accurate.setdefault(name, dt)
        print(row)
    print("  largest listed dt with max |q diff| < 1e-6:", accurate)

    # 3. timings, compile excluded (median of 5 after a warm-up)
    print("\ntimings (10 s step, one core; median of 5 after a warm-up; ns/RHS from CPU s):")
    head = ("gains", "dt", "noise", "steps", "RHS calls", "wall s", "CPU s", "ns/RHS")
    print("  {:<6} {:>8} {:<6} {:>7} {:>10} {:>8} {:>8} {:>7}".format(*head))
    for gname, Kg in GAINS.items():
        steps = {1e-3, accurate.get(gname, 1e-5), accurate.get(f"{gname} noisy", 1e-5)}
        for dt in sorted(steps, reverse=True):
            n = round(T1 / dt)
            for tab in (zero, table):

                def solve(Kg=Kg, dt=dt, n=n, tab=tab):
                    return rk4(nominal, nominal, LAM, Kg, PHI, qf, y0, dt, n, tab, Ts, n)

                wall, cpu = median_s(solve)
                print(
                    f"  {gname:<6} {dt:8.3g} {tab is table!s:<6} {n:7d} {4 * n:10d} {wall:8.4f} "
                    f"{cpu:8.4f} {cpu / (4 * n) * 1e9:7.0f}"
                )
    y = y0 + 0.01
    wall, _ = median_s(lambda: rhs(0.1, y, nominal, nominal, LAM, K, PHI, qf, table, Ts), 2000)
    print(f"  one allocating rhs() call from Python: {wall * 1e6:.2f} µs (dispatch included)")

    # 4. the Monte-Carlo loop: run.py's sweep conditions (±20 % arms, 40 % noise), one core
    n_mc, dt = 8, accurate.get("trial noisy", 1e-5)
    params, tables = [], []
    for i in range(n_mc):
        kp, kn = jax.random.split(jax.random.fold_in(jax.random.key(2), i))
        params.append(p.perturbed(kp, 0.2))
        d = gdsmc.noise_for_std(noise.std, Ts, kn)
        tables.append(np.asarray(jax.vmap(d)(Ts * (np.arange(int(T1 / Ts) + 2) + 0.5))))
    plants, tables = pack_many(params), np.stack(tables)
    n, every = round(T1 / dt), round(0.01 / dt)

    def mc():
        return rk4_many(plants, nominal, LAM, K, PHI, qf, y0, dt, n, tables, Ts, every)

    wall, cpu = median_s(mc, 3)
    _, rms = mc()
    print(
        f"\nrk4_many, {n_mc} perturbed noisy 10 s samples (trial gains, dt = {dt:g}, median of 3):"
        f" {wall / n_mc:.3f} s wall, {cpu / n_mc:.3f} s CPU per trajectory; rms_error "
        f"{rms.mean():.4g} (min {rms.min():.4g}, max {rms.max():.4g})"
    )


if __name__ == "__main__":
    main()
