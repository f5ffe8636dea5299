"""The exact gradient of cost∘simulate in λ and K (PAPER.md §3), by reverse mode
(`jax.grad`) and forward mode (`jax.jvp`, diffrax `ForwardMode`), against central finite
differences: what `gdsmc.tune` descends (tests/test_tune.py tests the loop itself).

Compile budget: every closed-loop gradient compiles for tens of seconds on a CPU, so this
module keeps two configurations that between them cover every factor, on one grid `TS`
(101 points on [0, T1 = 0.5 s]).
"""

import functools

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc

ARM = gdsmc.ContinuumArm()
REF = gdsmc.default_step(ARM)
PERTURBED = gdsmc.ContinuumArm(ARM.params.perturbed(jax.random.key(1), 0.2))
T1 = 0.5
TS = np.linspace(0.0, T1, 101)
K_WORKING = np.array([20.0, 20, 20, 0.5, 0.2, 0.1])


def rel_err(a, b):
    return float(abs(a - b) / abs(b))


# --- 1. gradients of cost∘simulate vs finite differences -------------------------------------

# Tight tolerances so the finite differences resolve the derivative. At rtol = 1e-9 the
# central difference in log-gain with h = 1e-4 has truncation error ~h² ≈ 5e-8 relative;
# any jump in the adaptive step sequence (a step accepted at θ + h, rejected at θ - h)
# adds (jump in J) / 2h. Measured agreement: 2e-9 to 4e-8 without noise, 4e-7 with it,
# against the 1e-5 asserted. (h = 1e-5 came within 2x of 1e-5 on the noisy case.)
GRAD_TOLS = dict(rtol=1e-9, atol=1e-11)
FD_H = 1e-4
GRAD_RTOL = 1e-5
COST = gdsmc.TrackingCost()
NOISE_STD = jnp.array([1.0, 1.0, 1.0, 0.05, 0.02, 0.01])


def closed_loop_cost(theta, base, plant, model, disturbance, adjoint):
    """J(log λ (6), log K (6)): the cost of the closed loop with those gains."""
    ctrl = eqx.tree_at(lambda c: (c.lam, c.K), base, (jnp.exp(theta[:6]), jnp.exp(theta[6:])))
    traj = gdsmc.simulate(
        plant,
        ctrl,
        REF,
        T1,
        model=model,
        disturbance=disturbance,
        ts=TS,
        adjoint=adjoint,
        throw=False,
        **GRAD_TOLS,
    )
    return COST(traj, REF), traj.ok


@eqx.filter_jit
def value_and_grad_reverse(theta, base, plant, model, disturbance):
    """jax.grad through diffrax's RecursiveCheckpointAdjoint (reverse mode)."""
    return jax.value_and_grad(closed_loop_cost, has_aux=True)(
        theta, base, plant, model, disturbance, diffrax.RecursiveCheckpointAdjoint()
    )


@eqx.filter_jit
def value_and_jvp_forward(theta, v, base, plant, model, disturbance):
    """The directional derivative along v by jax.jvp through diffrax's ForwardMode."""

    def f(th):
        return closed_loop_cost(th, base, plant, model, disturbance, diffrax.ForwardMode())

    c, dc, ok = jax.jvp(f, (theta,), (v,), has_aux=True)
    return c, ok, dc


# Two configurations: the paper's protocol (Rodas5P, the default solver, on the certain
# arm) in forward mode, what `tune` descends; and the PID surface, noise and the perturbed
# plant at once (adaptive `Tsit5`, the noisy default) in both modes. Reverse mode through
# Rodas5P (its W-matvec's second derivatives transposed: by far the longest compile in
# the suite on the arm) is checked against central differences on a user's plant in
# tests/test_conditions.py (`Objective(..., gradient="reverse")`). The "sat" law, whose
# kink at |S| = φ an adaptive solve's sensitivity resolves only like ~√rtol, is checked
# on the fixed-step solver, on the perturbed arm, in tests/test_smc_family.py (the
# linear + constant family).
GRAD_CASES = {
    "pd-tanh-clean-certain": dict(
        surface="pd", switching="tanh", noise=False, perturbed=False, reverse=False
    ),
    "pid-tanh-noise-perturbed": dict(
        surface="pid", switching="tanh", noise=True, perturbed=True, reverse=True
    ),
}
REVERSE_CASES = [name for name, spec in GRAD_CASES.items() if spec["reverse"]]


def _case(case):
    """The derivatives of J along a random direction and one coordinate: forward mode,
    central differences of its cost, and, for a reverse case, jax.grad (whose largest
    entry picks the coordinate; else log λ of s1)."""
    spec = GRAD_CASES[case]
    base = gdsmc.SlidingModeController(
        lam=jnp.full(6, 5.0),
        K=jnp.asarray(K_WORKING),
        phi=0.2,
        surface=spec["surface"],
        switching=spec["switching"],
    )
    plant, model = (PERTURBED, ARM) if spec["perturbed"] else (ARM, None)
    noise = gdsmc.noise_for_std(NOISE_STD, 0.005, jax.random.key(2)) if spec["noise"] else None
    args = (base, plant, model, noise)
    # Not exactly the working gains, so no two λ (or K) entries coincide.
    theta = jnp.log(jnp.concatenate([jnp.full(6, 5.0), jnp.asarray(K_WORKING)]))
    theta = theta + 0.1 * jax.random.uniform(jax.random.key(3), (12,), minval=-1.0, maxval=1.0)
    out = {"name": case, "directions": {}}
    i = 0
    if spec["reverse"]:
        (c, ok), g = value_and_grad_reverse(theta, *args)
        assert bool(ok)
        out.update(cost=float(c), grad=np.asarray(g))
        i = int(jnp.argmax(jnp.abs(g)))
    v = jax.random.normal(jax.random.key(4), (12,))
    v = v / jnp.linalg.norm(v)
    directions = {"random": v, f"coordinate {i}": jnp.zeros(12).at[i].set(1.0)}
    for name, d in directions.items():
        c0, ok0, jvp = value_and_jvp_forward(theta, d, *args)
        cp, okp, _ = value_and_jvp_forward(theta + FD_H * d, d, *args)
        cm, okm, _ = value_and_jvp_forward(theta - FD_H * d, d, *args)
        assert bool(ok0 & okp & okm)
        fd = float((cp - cm) / (2 * FD_H))
        row = dict(forward=float(jvp), fd=fd, cost_forward=float(c0))
        if spec["reverse"]:
            row["reverse"] = float(out["grad"] @ d)
        out["directions"][name] = row
        print(f"{case}, {name}: " + ", ".join(f"{k} {x:.10g}" for k, x in row.items()))
    return out


# Reverse mode through an adaptive solve recomputes the forward steps from diffrax's
# checkpoints, and is the derivative of the computed cost only where that recomputation
# rounds as the forward pass did; the noisy case checks it on the build users get.
@functools.cache
def _cases():
    return {case: _case(case) for case in GRAD_CASES}


@pytest.fixture(scope="module", params=list(GRAD_CASES))
def grad_case(request):
    return _cases()[request.param]


@pytest.fixture(scope="module", params=REVERSE_CASES)
def reverse_case(request):
    return _cases()[request.param]


def test_gradient_check_is_meaningful(grad_case):
    """Every direction tested has a derivative far above the FD resolution (~rtol / h =
    1e-5 of the cost)."""
    for name, d in grad_case["directions"].items():
        assert abs(d["fd"]) > 1e-2 * d["cost_forward"], (name, d)


def test_reverse_gradient_is_meaningful(reverse_case):
    """jax.grad has no zero entry, the coordinate tested is its largest, the random
    direction mixes all twelve gains, and the jvp's forward pass is the same solve."""
    g = reverse_case["grad"]
    assert np.all(np.isfinite(g)) and np.all(g != 0)
    for name, d in reverse_case["directions"].items():
        assert abs(d["reverse"]) > 1e-3 * np.linalg.norm(g), name
        # The forward pass of the jvp is the same solve, to the solver's tolerance.
        assert rel_err(d["cost_forward"], reverse_case["cost"]) < 1e-8


def test_reverse_mode_gradient_matches_fd(reverse_case):
    for name, d in reverse_case["directions"].items():
        assert rel_err(d["reverse"], d["fd"]) < GRAD_RTOL, (name, d)


def test_forward_mode_gradient_matches_fd(grad_case):
    for name, d in grad_case["directions"].items():
        assert rel_err(d["forward"], d["fd"]) < GRAD_RTOL, (name, d)


def test_forward_and_reverse_mode_agree(reverse_case):
    # Both differentiate the same discrete solve, up to how it resolves its steps.
    for name, d in reverse_case["directions"].items():
        assert rel_err(d["forward"], d["reverse"]) < 1e-7, (name, d)
