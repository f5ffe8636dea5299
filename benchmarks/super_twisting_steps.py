"""Why the super-twisting family takes 7.9x the paper SMC's steps: its ε.

    python benchmarks/super_twisting_steps.py

The linear + super-twisting family of `benchmarks/smc_family.py` (λ = 5, k1 = 2K,
k2 = 10K, φ = 0.2, tanh) on the default 10 s step test with the default solver (Rodas5P,
rtol 1e-6), for ε = 0 (`SuperTwisting`'s default) and ε > 0: the steps, the rejected steps
and the RMS tracking error, then the paper SMC's steps. With ε = 0 the term
-k1 |S|^(1/2) tanh(S/φ) ≈ -k1 S |S|^(1/2) / φ near the surface is C¹ but its second
derivative grows like |S|^(-1/2), where the solution spends the run; the adaptive
solver's error estimate, which assumes a smooth vector field, then forces small steps.
"""

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402

import gdsmc  # noqa: E402


def main():
    arm = gdsmc.ContinuumArm()
    ref = gdsmc.default_step(arm)
    K = jnp.array([50.0, 50, 50, 1, 1, 1])
    print("| ε | steps | rejected | RMS error |\n|---|---|---|---|")
    for eps in (0.0, 1e-4, 1e-3, 1e-2):
        reaching = gdsmc.SuperTwisting(2 * K, 10 * K, 0.2, eps=eps)
        ctrl = gdsmc.SlidingModeController(surface=gdsmc.LinearSurface(5.0), reaching=reaching)
        traj = gdsmc.simulate(arm, ctrl, ref, 10.0)
        rms = float(gdsmc.metrics.summary(traj, ref)["rms_error"])
        steps, rejected = (int(traj.stats[k]) for k in ("num_steps", "num_rejected_steps"))
        print(f"| {eps:g} | {steps} | {rejected} | {rms:.7g} |")
    paper = gdsmc.simulate(arm, gdsmc.SlidingModeController(5.0, K, 0.2), ref, 10.0)
    print(f"paper SMC: {int(paper.stats['num_steps'])} steps")


if __name__ == "__main__":
    main()
