"""The paper's figures 3-8 and the tuning convergence plot, from a reproduce_paper run.

Conventions (every panel): lengths as the displacement from the start in mm, angles in
rad, forces in N; one unit per axis; panel (row a, column i) of a force figure is F_ai,
the force of actuator line a of module i. Figure numbers belong to the caption of the
document that shows the figure, not to the figure itself.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from common import log_ticks  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

STYLE = {
    "smc": dict(color="tab:orange", label="trial-and-error SMC"),
    "gdsmc": dict(color="tab:blue", label="GD-SMC"),
}
TRANSIENT = 2.0
"""the step tests' transient [s]: the undisturbed figures show [0, TRANSIENT]"""
INSET = 1.0
"""the insets of the disturbed step responses show [0, INSET] [s]"""
SMOOTH = 0.05
"""window of the moving mean drawn over noisy forces [s]"""


def _modules(out) -> int:
    return int(np.asarray(out["ref"].q0).size) // 2


def _coordinate(y, j, n, kind):
    """Column j of a q / e series in display units: lengths in mm (q: from the start)."""
    if j >= n:
        return y[:, j]
    return 1e3 * (y[:, j] - y[0, j]) if kind == "q" else 1e3 * y[:, j]


def _coordinate_label(j, n, kind):
    i = j % n + 1
    if kind == "q":
        return f"Δs{i} [mm]" if j < n else f"θ{i} [rad]"
    return f"error of s{i} [mm]" if j < n else f"error of θ{i} [rad]"


def _grid(n, kind):
    """Two rows of n panels, a column per module: its length (or actuator 1) on top, its
    angle (or actuator 2) below. (The title goes on the legend, `_legend`.)"""
    fig, axes = plt.subplots(2, n, figsize=(3.6 * n, 5.6), sharex=True, layout="constrained")
    axes = np.asarray(axes).reshape(2, n)
    for i in range(n):
        axes[0, i].set_title(f"module {i + 1}")
        axes[1, i].set_xlabel("time [s]")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    if kind == "F":
        fig.supylabel("F_ai: actuator line a of module i [N]", fontsize=9)
    return fig, axes


def _panels(axes, n):
    """(axis, column of q / F, row a, module i) for every panel."""
    for a in range(2):
        for i in range(n):
            yield axes[a, i], a * n + i, a, i


def _legend(fig, axes, title):
    """One legend above the panels, titled with what the figure shows."""
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="outside upper center", ncol=len(labels), fontsize=9,
        title=title, title_fontsize=11, frameon=False,
    )  # fmt: skip


def iterate_figures(out, save):
    """Figures 3 and 4: coordinates and errors at the tuning iterates, over the transient."""
    cmap = plt.get_cmap("viridis")
    snaps = out["snapshots"]
    n = _modules(out)
    for name, kind, title in (
        ("fig3_gd_trajectories", "q", "Step response at iterates of gradient descent"),
        ("fig4_gd_errors", "e", "Tracking error at iterates of gradient descent"),
    ):
        fig, axes = _grid(n, kind)
        for k, (it, tr) in enumerate(snaps):
            ts, y = np.asarray(tr.ts), np.asarray(getattr(tr, kind))
            color = cmap(k / max(len(snaps) - 1, 1))
            for ax, j, _, _ in _panels(axes, n):
                y_j = _coordinate(y, j, n, kind)
                ax.plot(ts, y_j, color=color, lw=1.2, label=f"iteration {it}")
        for ax, j, _, _ in _panels(axes, n):
            if kind == "q":
                _reference(ax, snaps[0][1], out["ref"], j, n)
            else:
                ax.axhline(0, color="k", lw=0.6)
            ax.set_ylabel(_coordinate_label(j, n, kind))
            ax.set_xlim(0, min(TRANSIENT, float(ts[-1])))
        _legend(fig, axes, title)
        save(fig, name)


def _reference(ax, tr, ref, j, n):
    q0 = np.asarray(tr.q)[0]
    q_d = np.asarray(ref(float(np.asarray(tr.ts)[-1]))[0])
    value = q_d[j] if j >= n else 1e3 * (q_d[j] - q0[j])
    ax.axhline(value, color="k", ls="--", lw=0.8, label="reference")


def _moving_mean(ts, y, window):
    """The centred moving mean over `window` seconds (fewer samples at the ends)."""
    k = max(int(round(window / float(ts[1] - ts[0]))), 1)
    ones = np.ones(k)
    return np.convolve(y, ones, mode="same") / np.convolve(np.ones_like(y), ones, mode="same")


def comparison_figures(out, save):
    """Figures 5-8: both controllers, without disturbance (over the transient) and with
    the 40% noise (the whole test, an inset over its first second; forces as a moving mean
    over the raw trace)."""
    n = _modules(out)
    for name, cond, kind, title in (
        ("fig5_tracking", "nominal", "q", "Step tracking, no disturbance"),
        ("fig6_tracking_disturbed", "disturbed", "q", "Step tracking, 40% band-limited noise"),
        ("fig7_forces", "nominal", "F", "Actuator forces, no disturbance"),
        ("fig8_forces_disturbed", "disturbed", "F", "Actuator forces, 40% band-limited noise"),
    ):
        fig, axes = _grid(n, kind)
        insets = {}
        if kind == "q" and cond != "nominal":
            insets = {j: _inset(ax) for ax, j, _, _ in _panels(axes, n)}
        for ctrl in ("smc", "gdsmc"):
            tr = out["trajs"][ctrl][cond]
            ts, y = np.asarray(tr.ts), np.asarray(getattr(tr, kind))
            for ax, j, a, i in _panels(axes, n):
                if kind == "F":
                    col = y[:, 2 * i + a]  # F = (F11, F21, ..., F1n, F2n)
                    _force(ax, ts, col, noisy=cond != "nominal", style=STYLE[ctrl])
                    continue
                for target in (ax, insets.get(j)):
                    if target is not None:
                        target.plot(ts, _coordinate(y, j, n, kind), lw=1.0, **STYLE[ctrl])
        for ax, j, a, i in _panels(axes, n):
            if kind == "q":
                _reference(ax, out["trajs"]["smc"][cond], out["ref"], j, n)
                ax.set_ylabel(_coordinate_label(j, n, kind))
            else:
                ax.set_ylabel(f"F{a + 1}{i + 1} [N]")
            if cond == "nominal":
                ax.set_xlim(0, min(TRANSIENT, float(ts[-1])))
        _legend(fig, axes, title)
        save(fig, name)


def _inset(ax):
    """An inset over the first INSET seconds: the step's transient, which the whole test's
    axis squeezes into its first tick."""
    inset = ax.inset_axes([0.5, 0.08, 0.46, 0.5])
    inset.set_xlim(0, INSET)
    inset.set_xticks(np.linspace(0, INSET, 3))
    inset.tick_params(labelsize=7)
    inset.grid(alpha=0.3)
    return inset


def _force(ax, ts, f, *, noisy, style):
    if not noisy:
        ax.plot(ts, f, lw=1.0, **style)
        return
    ax.plot(ts, f, lw=0.4, alpha=0.25, color=style["color"])
    label = f"{style['label']} ({1e3 * SMOOTH:g} ms mean)"
    ax.plot(ts, _moving_mean(ts, f, SMOOTH), lw=1.4, color=style["color"], label=label)


def convergence_figure(out, save):
    """Cost, λ and K (lengths and angles apart: one unit per axis) against iteration."""
    h = out["tune"].history
    it = np.arange(len(h["cost"]))
    n = _modules(out)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.8), layout="constrained")
    fig.suptitle("Gradient descent on λ and K (exact gradient)")
    axes[0].plot(it, h["cost"], "k.-")
    axes[0].set_ylabel("cost J")
    axes[0].set_yscale("log")
    lam, K = np.asarray(h["lam"]), np.asarray(h["K"])
    panels = (
        (axes[1], lam, range(2 * n), "λ [1/s]"),
        (axes[2], K, range(n), "K on the lengths [N]"),
        (axes[3], K, range(n, 2 * n), "K on the angles [N m]"),
    )
    for ax, vals, cols, label in panels:
        for j in cols:
            ax.plot(it, vals[:, j], label=("s" if j < n else "θ") + str(j % n + 1))
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.legend(fontsize=8, ncol=2)
    for ax in axes:
        ax.set_xlabel("iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3, which="both")
        log_ticks(ax)
    save(fig, "convergence")


def paper_figures(out, save):
    iterate_figures(out, save)
    comparison_figures(out, save)
    convergence_figure(out, save)
