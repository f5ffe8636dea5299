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


def forward_gradient(loss):
    """(lam, K) -> d loss / d(lam, K), jitted, in forward mode (what `tune` uses)."""
    import diffrax
    import equinox as eqx
    import jax

    return eqx.filter_jit(
        lambda lam, Kg: jax.jacfwd(lambda p: loss(*p, diffrax.ForwardMode()))((lam, Kg))
    )
