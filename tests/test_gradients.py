"""The exact gradient of cost∘simulate in λ and K (PAPER.md §3), by reverse mode
(`jax.grad`) and forward mode (`jax.jvp`, diffrax `ForwardMode`), against central finite
differences: what `gdsmc.tune` descends (tests/test_tune.py tests the loop itself).

Compile budget: every closed-loop gradient compiles for tens of seconds on a CPU, so this
module keeps three configurations that between them cover every factor, on one grid `TS`
(101 points on [0, T1 = 0.5 s]).
"""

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


def closed_loop_cost(theta, base, plant, model, disturbance, solver, adjoint):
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
        solver=solver,
        adjoint=adjoint,
        throw=False,
        **GRAD_TOLS,
    )
    return COST(traj, REF), traj.ok


@eqx.filter_jit
def value_and_grad_reverse(theta, base, plant, model, disturbance, solver):
    """jax.grad through diffrax's RecursiveCheckpointAdjoint (reverse mode)."""
    return jax.value_and_grad(closed_loop_cost, has_aux=True)(
        theta, base, plant, model, disturbance, solver, diffrax.RecursiveCheckpointAdjoint()
    )


@eqx.filter_jit
def value_and_jvp_forward(theta, v, base, plant, model, disturbance, solver):
    """The directional derivative along v by jax.jvp through diffrax's ForwardMode."""

    def f(th):
        return closed_loop_cost(th, base, plant, model, disturbance, solver, diffrax.ForwardMode())

    c, dc, ok = jax.jvp(f, (theta,), (v,), has_aux=True)
    return c, ok, dc


# Three configurations cover every factor (each one costs tens of seconds to compile):
# the paper's protocol; PID surface, noise and the perturbed plant at once (adaptive
# `Tsit5`, the noisy default); and the sat law.
#
# sat is checked on the fixed-step solver: its vector field has a kink at |S| = φ, and in
# an adaptive step across the kink the sensitivity has a first-order local error while the
# solution, which the step-size controller watches, has a second-order one, so the
# adaptive solve's derivative converges to the true one only like ~√rtol (measured on this
# case: 4e-5, 1.7e-5, 7e-6 relative at rtol 1e-9, 1e-10, 1e-11), not to 1e-5 at a usable
# tolerance. On a fixed grid there is no such error: the derivative is that of the
# computed cost, and central differences confirm it to ~1e-7.
GRAD_CASES = {
    "pd-tanh-clean-certain": dict(surface="pd", switching="tanh", noise=False, perturbed=False),
    "pid-tanh-noise-perturbed": dict(surface="pid", switching="tanh", noise=True, perturbed=True),
    "pid-sat-clean-perturbed-fixedstep": dict(
        surface="pid", switching="sat", noise=False, perturbed=True, solver=gdsmc.FixedStep(1e-4)
    ),
}


@pytest.fixture(scope="module", params=list(GRAD_CASES))
def grad_case(request):
    spec = GRAD_CASES[request.param]
    base = gdsmc.SlidingModeController(
        lam=jnp.full(6, 5.0),
        K=jnp.asarray(K_WORKING),
        phi=0.2,
        surface=spec["surface"],
        switching=spec["switching"],
    )
    plant, model = (PERTURBED, ARM) if spec["perturbed"] else (ARM, None)
    noise = gdsmc.noise_for_std(NOISE_STD, 0.005, jax.random.key(2)) if spec["noise"] else None
    args = (base, plant, model, noise, spec.get("solver"))
    # Not exactly the working gains, so no two λ (or K) entries coincide.
    theta = jnp.log(jnp.concatenate([jnp.full(6, 5.0), jnp.asarray(K_WORKING)]))
    theta = theta + 0.1 * jax.random.uniform(jax.random.key(3), (12,), minval=-1.0, maxval=1.0)
    (c, ok), g = value_and_grad_reverse(theta, *args)
    assert bool(ok)

    v = jax.random.normal(jax.random.key(4), (12,))
    v = v / jnp.linalg.norm(v)
    i = int(jnp.argmax(jnp.abs(g)))
    directions = {"random": v, f"coordinate {i}": jnp.zeros(12).at[i].set(1.0)}
    out = {"name": request.param, "cost": float(c), "grad": np.asarray(g), "directions": {}}
    for name, d in directions.items():
        c0, ok0, jvp = value_and_jvp_forward(theta, d, *args)
        cp, okp, _ = value_and_jvp_forward(theta + FD_H * d, d, *args)
        cm, okm, _ = value_and_jvp_forward(theta - FD_H * d, d, *args)
        assert bool(ok0 & okp & okm)
        fd = float((cp - cm) / (2 * FD_H))
        out["directions"][name] = dict(
            reverse=float(g @ d), forward=float(jvp), fd=fd, cost_forward=float(c0)
        )
        print(
            f"{request.param}, {name}: d/dθ J = {float(g @ d):.10g} (reverse), "
            f"{float(jvp):.10g} (forward), {fd:.10g} (FD); relative errors vs FD: "
            f"{rel_err(float(g @ d), fd):.1e}, {rel_err(float(jvp), fd):.1e}"
        )
    return out


def test_gradient_check_is_meaningful(grad_case):
    """Every direction tested has a derivative well above the FD resolution, and the
    random direction mixes all twelve gains."""
    g = grad_case["grad"]
    assert np.all(np.isfinite(g)) and np.all(g != 0)
    for name, d in grad_case["directions"].items():
        assert abs(d["reverse"]) > 1e-3 * np.linalg.norm(g), name
        # The forward pass of the jvp is the same solve, to the solver's tolerance.
        assert rel_err(d["cost_forward"], grad_case["cost"]) < 1e-8


def test_reverse_mode_gradient_matches_fd(request, grad_case):
    for name, d in grad_case["directions"].items():
        assert rel_err(d["reverse"], d["fd"]) < GRAD_RTOL, (name, d)


def test_forward_mode_gradient_matches_fd(grad_case):
    for name, d in grad_case["directions"].items():
        assert rel_err(d["forward"], d["fd"]) < GRAD_RTOL, (name, d)


def test_forward_and_reverse_mode_agree(request, grad_case):
    # Both differentiate the same discrete solve, up to how it resolves its steps.
    for name, d in grad_case["directions"].items():
        assert rel_err(d["forward"], d["reverse"]) < 1e-7, (name, d)
