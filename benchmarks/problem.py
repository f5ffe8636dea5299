"""The problem every benchmark times: the 10 s default step test of the nominal arm under
the trial-and-error SMC of experiments/ (λ = 5, K = (50, 50, 50, 1, 1, 1), φ = 0.2), and the
tracking cost as a function of the 12 gains.

gdsmc is imported when a function is called, not at import, so that a worker process can
configure JAX first (float64, the compilation cache, EQX_ON_ERROR; see compile_times.py).
"""

import numpy as np

T1 = 10.0
LAM = np.full(6, 5.0)
K = np.array([50.0, 50, 50, 1, 1, 1])
PHI = 0.2


def step_test():
    """(arm, reference, controller): the nominal arm, its default step, the trial SMC."""
    import jax.numpy as jnp

    import gdsmc

    arm = gdsmc.ContinuumArm()
    return (
        arm,
        gdsmc.default_step(arm),
        gdsmc.SlidingModeController(jnp.asarray(LAM), jnp.asarray(K), PHI),
    )


def gain_cost(arm, ref, ctrl, t1=T1):
    """loss(lam, K, adjoint): the `TrackingCost` of the closed loop with these gains."""
    import equinox as eqx

    import gdsmc

    cost = gdsmc.TrackingCost()

    def loss(lam, Kg, adjoint):
        c = eqx.tree_at(lambda c: (c.lam, c.K), ctrl, (lam, Kg))
        return cost(gdsmc.simulate(arm, c, ref, t1, adjoint=adjoint, throw=False), ref)

    return loss


def tune_gradient(arm, ref, ctrl, t1=T1, workers=None, mode=None):
    """() -> (cost, gradient in log-gains, ok): one evaluation of `tune`'s gradient, through
    the code `tune` runs: `mode` "forward" (the default, `AUTODIFF_MODE`: 12 tangents in
    `workers` groups side by side), "reverse" or "fd" (25 solves in `workers` groups);
    `workers` default `gdsmc.parallel.default_workers()`."""

    import jax

    import gdsmc

    objective = gdsmc.Objective(
        arm, ctrl, ref, t1, gradient="autodiff" if mode is None else mode, workers=workers
    )
    theta = objective.params
    key = jax.random.key(0)
    return lambda: objective.evaluate(theta, key)


def tune_layout(mode, workers):
    """How `tune` has run its `mode` gradients in this process, in words: in `workers`
    groups side by side, or, if `gdsmc.parallel.blocks_the_pool` said no for any of them
    (batched LAPACK calls), FD's points in one program and forward mode's groups one
    after another (the rule of `Objective.evaluate`)."""
    import importlib

    objective = importlib.import_module("gdsmc.objective")
    fn = objective._costs if mode == "fd" else objective._tangents
    blocked = any(b for key, b in objective._BLOCKS.items() if key[0] is fn)
    if not blocked:
        return f"in {workers} group(s) side by side"
    return "in one program" if mode == "fd" else f"in {workers} group(s) one after another"
