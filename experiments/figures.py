"""The paper's figures 3-8 and the tuning convergence plot, from a reproduce_paper run."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def joints(n: int) -> tuple[str, ...]:
    """Labels of an n-module arm's coordinates: s1..sn, θ1..θn."""
    return (*(f"s{i} [m]" for i in range(1, n + 1)), *(f"θ{i} [rad]" for i in range(1, n + 1)))


def errors(n: int) -> tuple[str, ...]:
    return tuple(f"e {label}" for label in joints(n))


def forces(n: int) -> tuple[str, ...]:
    """Labels of the inputs F = (F11, F21, ..., F1n, F2n)."""
    return tuple(f"F{a}{i} [N]" for i in range(1, n + 1) for a in (1, 2))


def _modules(out) -> int:
    return int(np.asarray(out["ref"].q0).size) // 2


STYLE = {
    "smc": dict(color="tab:orange", label="trial-and-error SMC"),
    "gdsmc": dict(color="tab:blue", label="GD-SMC"),
}


def _grid(title, n=3):
    """Two rows of n panels (lengths, then angles; or each module's two inputs)."""
    fig, axes = plt.subplots(2, n, figsize=(4 * n, 6), sharex=True, constrained_layout=True)
    fig.suptitle(title)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    return fig, axes.ravel()


def _save(fig, path):
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _reference(ax, ts, ref, j):
    q_d = np.array([np.asarray(ref(t)[0])[j] for t in (ts[0], ts[-1])])
    ax.axhline(q_d[-1], color="k", ls="--", lw=0.8, label="reference")


def iterate_figures(out, path):
    """Figures 3 and 4: joint trajectories and errors at tuning iterates."""
    ref = out["ref"]
    cmap = plt.get_cmap("viridis")
    snaps = out["snapshots"]
    n = _modules(out)
    for name, fields, title, labels in (
        (
            "fig3_gd_trajectories.png",
            "q",
            "Fig. 3: trajectories during gradient descent",
            joints(n),
        ),
        ("fig4_gd_errors.png", "e", "Fig. 4: tracking errors during gradient descent", errors(n)),
    ):
        fig, axes = _grid(title, n)
        for k, (it, tr) in enumerate(snaps):
            ts, y = np.asarray(tr.ts), np.asarray(getattr(tr, fields))
            color = cmap(k / max(len(snaps) - 1, 1))
            for j, ax in enumerate(axes):
                ax.plot(ts, y[:, j], color=color, lw=1.2, label=f"iteration {it}")
        for j, ax in enumerate(axes):
            if fields == "q":
                _reference(ax, ts, ref, j)
            else:
                ax.axhline(0, color="k", lw=0.6)
            ax.set_ylabel(labels[j])
        axes[0].legend(fontsize=8)
        _save(fig, path(name))


def comparison_figures(out, path):
    """Figures 5-8: both controllers, without and with disturbance."""
    ref = out["ref"]
    n = _modules(out)
    for name, cond, field, title, labels in (
        ("fig5_tracking.png", "nominal", "q", "Fig. 5: step tracking, no disturbance", joints(n)),
        (
            "fig6_tracking_disturbed.png",
            "disturbed",
            "q",
            "Fig. 6: step tracking, 40% band-limited noise",
            joints(n),
        ),
        ("fig7_forces.png", "nominal", "F", "Fig. 7: actuator forces, no disturbance", forces(n)),
        (
            "fig8_forces_disturbed.png",
            "disturbed",
            "F",
            "Fig. 8: actuator forces, 40% band-limited noise",
            forces(n),
        ),
    ):
        fig, axes = _grid(title, n)
        for ctrl in ("smc", "gdsmc"):
            tr = out["trajs"][ctrl][cond]
            ts, y = np.asarray(tr.ts), np.asarray(getattr(tr, field))
            for j, ax in enumerate(axes):
                ax.plot(ts, y[:, j], lw=1.0, alpha=0.85, **STYLE[ctrl])
        for j, ax in enumerate(axes):
            if field == "q":
                _reference(ax, ts, ref, j)
            ax.set_ylabel(labels[j])
        axes[0].legend(fontsize=8)
        _save(fig, path(name))


def convergence_figure(out, path):
    """Cost, λ and K against iteration."""
    h = out["tune"].history
    it = np.arange(len(h["cost"]))
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), constrained_layout=True)
    fig.suptitle("Gradient descent on λ and K (exact gradient)")
    axes[0].plot(it, h["cost"], "k.-")
    axes[0].set_ylabel("cost J")
    names = [label.split()[0] for label in joints(_modules(out))]
    for ax, field, unit in ((axes[1], "lam", "λ [1/s]"), (axes[2], "K", "K [N, N m]")):
        vals = np.asarray(h[field])
        for j in range(vals.shape[1]):
            ax.plot(it, vals[:, j], label=names[j])
        ax.set_ylabel(unit)
        ax.set_yscale("log")
    axes[2].legend(fontsize=8, ncol=2)
    for ax in axes:
        ax.set_xlabel("iteration")
    _save(fig, path("convergence.png"))


def paper_figures(out, path):
    iterate_figures(out, path)
    comparison_figures(out, path)
    convergence_figure(out, path)
