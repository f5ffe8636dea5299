"""Closed-loop performance metrics: step-response characteristics and tracking summaries.

Everything here is pure JAX on arrays, so it can be `jit`-ed, `vmap`-ed over batches of
trajectories, and run on the device next to the simulation that produced them.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

STEP_INFO_KEYS = (
    "overshoot",
    "rise_time",
    "settling_time",
    "steady_state_error",
    "peak",
    "peak_time",
)

SUMMARY_KEYS = (
    "rms_error",
    "rms_error_joint",
    "iae",
    "ise",
    "itae",
    "overshoot_pct",
    "settling_time",
    "control_rms",
    "control_peak",
    "chattering",
    "chattering_index",
    "control_effort",
    "reaching_time",
    "steady_state_error",
)

# The share of the run at its end over which `summary`'s steady_state_error averages.
STEADY_STATE_FRACTION = 0.1
# `summary`'s reaching_time: ‖S‖₂ down to this fraction of its largest value.
REACHED_FRACTION = 0.01

# The `summary` metrics that are NaN on a good run that never gets there (never settles,
# never reaches the surface): "not reached", not a failure. Every other `summary` metric is
# finite on a run whose saved values are.
UNREACHED_KEYS = ("settling_time", "reaching_time")

# The scalar headline numbers of a run: what sweeps keep per sample and tables report.
HEADLINE_KEYS = (
    "rms_error",
    "overshoot_pct",
    "settling_time",
    "control_rms",
    "chattering",
    "iae",
    "control_peak",
)


def applied_force(traj) -> Float[Array, "T m"]:
    """The actuator inputs the plant received: `traj.F_applied` where the trajectory holds
    it (an actuator's output; in the sampled loop with a delay, the command that has
    arrived), else the command `traj.F` (they are the same without an actuator or delay).

    The one rule for which F a metric reads: effort and chattering are what the arm
    receives, so `summary`'s control metrics and `gdsmc.TrackingCost` read this; a metric
    about the command itself (how often it exceeds a limit) reads `traj.F`."""
    F = getattr(traj, "F_applied", None)
    return jnp.asarray(traj.F if F is None else F)


def _first_true(mask: Bool[Array, " T"]) -> tuple[Array, Array]:
    """Index of the first `True` in `mask`, and whether there is one."""
    # argmax of a boolean array returns the first maximum, i.e. the first True.
    return jnp.argmax(mask), jnp.any(mask)


def _step_info_1d(ts, y, y0, yf, *, settling, rise) -> dict[str, Array]:
    yout = y - y0
    inf_value = yf - y0
    sgn = jnp.sign(inf_value)
    stepped = inf_value != 0
    # Only ever divided by where `stepped`; a dummy 1 keeps the unused branch NaN-free.
    safe_inf = jnp.where(stepped, inf_value, 1.0)

    # Rise time, written exactly as python-control does so that threshold ties fall the
    # same way. With sgn = 0 (no step) both tests hold at sample 0, giving rise time 0.
    lo, lo_found = _first_true(sgn * (yout - rise[0] * inf_value) >= 0)
    hi, hi_found = _first_true(sgn * (yout - rise[1] * inf_value) >= 0)
    # python-control raises IndexError when a threshold is never reached; NaN instead.
    rise_time = jnp.where(lo_found & hi_found, ts[hi] - ts[lo], jnp.nan)

    # python-control's band |y/yfinal - 1| >= threshold, kept in that division form for
    # bit-identical comparisons. With no step it is meaningless (0/0), so the band is
    # instead taken relative to the channel's own largest excursion |y - y0|.
    excursion = jnp.max(jnp.abs(yout))
    outside = jnp.where(
        stepped,
        jnp.abs(yout / safe_inf - 1) >= settling,
        jnp.abs(yout) > settling * excursion,
    )
    n = ts.shape[0]
    # Index of the last outside sample, plus one: the first sample from which it stays in.
    settled = jnp.where(jnp.any(outside), n - jnp.argmax(outside[::-1]), 0)
    settling_time = jnp.where(settled < n, ts[jnp.minimum(settled, n - 1)], jnp.nan)

    # python-control's overshoot, including its |max(sgn*y)| quirk for responses that go
    # the wrong way; with no step sgn = 0 makes dy_os = 0 and hence overshoot 0.
    dy_os = jnp.abs(jnp.max(sgn * yout)) - jnp.abs(inf_value)
    overshoot = jnp.where(dy_os > 0, jnp.abs(100.0 * dy_os / safe_inf), 0.0)

    peak_index = jnp.argmax(jnp.abs(yout))
    return {
        "overshoot": overshoot,
        "rise_time": rise_time,
        "settling_time": settling_time,
        "steady_state_error": jnp.abs(y[-1] - yf),
        "peak": jnp.abs(yout[peak_index]),
        "peak_time": ts[peak_index],
    }


def step_info(
    ts: Float[Array, " T"],
    y: Float[Array, "T n"],
    y0: Float[Array, " n"],
    yf: Float[Array, " n"],
    settling: float = 0.02,
    rise: tuple[float, float] = (0.1, 0.9),
) -> dict[str, Float[Array, " n"]]:
    """Step-response characteristics per channel, sample for sample as `control.step_info`.

    Each channel is the python-control time-series `step_info` of the response `y - y0`
    with final value `yf - y0`, so a step down (`yf < y0`) is handled as python-control
    handles a negative final value. All quantities are read off the samples: no
    interpolation between them.

    **Arguments:**

    - `ts`: (T,) sample times, increasing.
    - `y`: (T, n) response, or (T,) for a single channel.
    - `y0`: (n,) value before the step (or scalar for a single channel).
    - `yf`: (n,) commanded final value (or scalar for a single channel).
    - `settling`: settling band, as a fraction of the step amplitude |yf - y0|.
    - `rise`: (lower, upper) fractions of the step between which the rise time is measured.

    **Returns:**

    A dict of (n,) arrays (scalars for 1-D `y`):

    - `overshoot`: % by which the peak of `y - y0` in the step's direction exceeds
      |yf - y0|, relative to |yf - y0|; 0 if it never does.
    - `rise_time`: time from the first sample at or beyond `rise[0]` of the step to the
      first at or beyond `rise[1]`; NaN if the response never gets there (python-control
      raises).
    - `settling_time`: time of the first sample after which `|(y - y0)/(yf - y0) - 1|`
      stays below `settling`; NaN if the last sample is still outside (as python-control).
    - `steady_state_error`: |y[-1] - yf|, the absolute error at the last sample.
    - `peak`: max |y - y0| (python-control's `Peak`, of the shifted response).
    - `peak_time`: time of the first sample attaining `peak`.

    A channel with no step (`yf == y0`) has `overshoot` 0 and `rise_time` 0, and its
    `settling_time` is taken against a band of `settling` times its own largest excursion
    max |y - y0| (the first sample, `ts[0]`, if it never moves). python-control instead
    falls back to the last sample as final value; compare it only on stepped channels.
    """
    ts = jnp.asarray(ts)
    y = jnp.asarray(y)
    y0 = jnp.asarray(y0)
    yf = jnp.asarray(yf)
    fn = functools.partial(_step_info_1d, ts, settling=settling, rise=rise)
    if y.ndim == 1:
        return fn(y, y0, yf)
    y0 = jnp.broadcast_to(y0, y.shape[1:])
    yf = jnp.broadcast_to(yf, y.shape[1:])
    return jax.vmap(fn, in_axes=(1, 0, 0))(y, y0, yf)


def summary(traj, reference) -> dict[str, Array]:
    """Scalar tracking and control-effort metrics of one closed-loop trajectory.

    **Arguments:**

    - `traj`: anything with array attributes `ts` (T,), `q` (T, n), `e` (T, n) = q - q_d,
      `S` (T, n) the sliding surface and `F` (T, m), optionally `F_applied` (T, m), such
      as a `gdsmc.Trajectory`. The control metrics read the force the plant received,
      `applied_force(traj)` (F below).
    - `reference`: callable `reference(t) -> (q_d, qd_d, qdd_d)` with attribute `q0` (n,),
      such as a step reference. The step is taken from `q0` to `reference(ts[-1])[0]`.

    **Returns:**

    A dict of scalars, except `rms_error_joint`:

    - `rms_error`: RMS of `e` over all joints and samples (a plain sample mean, which is
      the time RMS on the uniform grids `simulate` saves on).
    - `rms_error_joint`: (n,) per-joint RMS of `e` over samples.
    - `iae`, `ise`, `itae`: trapezoid-rule time integrals of Σ_j |e_j|, Σ_j e_j² and
      (t - ts[0]) Σ_j |e_j|.
    - `overshoot_pct`: largest `step_info` overshoot (%) over joints with a nonzero step;
      0 if no joint is stepped.
    - `settling_time`: largest `step_info` settling time over joints with a nonzero step
      (over all joints, by `step_info`'s no-step convention, if none is stepped); NaN if
      any of those joints has not settled by the last sample.
    - `control_rms`: RMS of `F` over all actuators and samples.
    - `control_peak`: max |F|.
    - `chattering`: mean over intervals and actuators of |ΔF/Δt| between consecutive
      saved samples: a sample-based index that depends on the saving grid, so compare it
      only between runs saved on the same grid.

    The sliding-mode metrics, on the saved grid t_0 < ... < t_end:

    - `chattering_index`: Σ_k Σ_j |F_j(t_{k+1}) - F_j(t_k)| / (t_end - t_0), the total
      variation of the actuator inputs per second (N/s). It depends on the grid (a finer
      grid sees more of a fast oscillation): compare runs saved on the same grid. In a
      sampled loop (`simulate(..., sample_time=T)`) the held input's whole variation is
      counted only on a grid with a point in every hold interval, such as
      `ts=np.arange(K + 1) * T`; the default grid keeps every j-th sample of a run of
      more than 1,000 samples (`gdsmc.digital.default_ts`) and reads low when the
      input switches between samples.
    - `control_effort`: ∫ Σ_j F_j² dt by the trapezoid rule (N² s).
    - `reaching_time`: the first saved t at or after the peak of ‖S(t)‖₂ with ‖S(t)‖₂ ≤
      0.01 max_t ‖S(t)‖₂ (s, on the run's clock, as `settling_time`): the end of the
      reaching phase. A run that starts at rest on the reference has S = 0 until the
      reference first moves (a `Step` at t0 > 0, a `SmoothStep`), so the peak, and the
      search, come after that move. NaN if ‖S‖ never comes back within 1% of its peak,
      and on a failed run (`traj.ok` False, or a non-finite ‖S‖).
    - `steady_state_error`: the mean of ‖e(t)‖₂ over the saved t ≥ t_0 + 0.9 (t_end - t_0)
      (not `step_info`'s |y[-1] - yf| of the same name, which is per joint at the last
      sample).
    """
    ts = jnp.asarray(traj.ts)
    q = jnp.asarray(traj.q)
    e = jnp.asarray(traj.e)
    F = applied_force(traj)
    q0 = jnp.asarray(reference.q0)
    qf = jnp.asarray(reference(ts[-1])[0])

    abs_e = jnp.sum(jnp.abs(e), axis=1)
    sq_e = jnp.sum(e**2, axis=1)

    info = step_info(ts, q, q0, qf)
    stepped = qf != q0
    any_stepped = jnp.any(stepped)
    overshoot = jnp.max(jnp.where(stepped, info["overshoot"], 0.0))
    # Non-stepped joints are masked with -inf rather than dropped, keeping shapes static;
    # jnp.max still propagates a NaN (unsettled) from any joint left in.
    considered = stepped | ~any_stepped
    settling_time = jnp.max(jnp.where(considered, info["settling_time"], -jnp.inf))

    dF_dt = jnp.diff(F, axis=0) / jnp.diff(ts)[:, None]
    duration = ts[-1] - ts[0]
    reaching_time = _reaching_time(ts, jnp.asarray(traj.S), getattr(traj, "ok", True))
    late = ts >= ts[0] + (1 - STEADY_STATE_FRACTION) * duration
    e_norm = jnp.linalg.norm(e, axis=1)
    return {
        "rms_error": jnp.sqrt(jnp.mean(e**2)),
        "rms_error_joint": jnp.sqrt(jnp.mean(e**2, axis=0)),
        "iae": jnp.trapezoid(abs_e, ts),
        "ise": jnp.trapezoid(sq_e, ts),
        "itae": jnp.trapezoid((ts - ts[0]) * abs_e, ts),
        "overshoot_pct": overshoot,
        "settling_time": settling_time,
        "control_rms": jnp.sqrt(jnp.mean(F**2)),
        "control_peak": jnp.max(jnp.abs(F)),
        "chattering": jnp.mean(jnp.abs(dF_dt)),
        "chattering_index": jnp.sum(jnp.abs(jnp.diff(F, axis=0))) / duration,
        "control_effort": jnp.trapezoid(jnp.sum(F**2, axis=1), ts),
        "reaching_time": reaching_time,
        "steady_state_error": jnp.mean(e_norm, where=late),
    }


def _reaching_time(ts, S, ok) -> Array:
    """`summary`'s reaching_time: the first saved t from the peak of ‖S‖₂ on with ‖S‖₂ ≤
    `REACHED_FRACTION` of that peak; NaN if none, or if the run failed."""
    S_norm = jnp.linalg.norm(S, axis=1)
    peak = jnp.argmax(S_norm)
    after = jnp.arange(S_norm.shape[0]) >= peak
    reached, any_reached = _first_true(after & (S_norm <= REACHED_FRACTION * S_norm[peak]))
    valid = any_reached & jnp.asarray(ok) & jnp.all(jnp.isfinite(S_norm))
    return jnp.where(valid, ts[reached], jnp.nan)
