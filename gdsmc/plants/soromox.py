"""SoRoMoX soft robots as gdsmc plants (`pip install -e ".[soromox]"`).

`SoRoMoX(robot)` wraps a fixed-base SoRoMoX `SoftRobot` (for example a `PlanarPCS`: a rod
of piecewise-constant-strain segments) as a gdsmc `Plant`, so `simulate`, `tune` and
`sweep` run gdsmc's controllers on it. The coordinates are SoRoMoX's: q is the robot's
active strain minus its reference strain (for a planar PCS, per segment, bending κ in
1/m, axial stretch σx - 1 and shear σy; q = 0 is the straight, unstretched rod), and the
inputs are SoRoMoX's actuator controls u.

The equations of motion are SoRoMoX's own (`SoftRobot.forward_dynamics`):

    M(q) q̈ + C(q, q̇) q̇ + G(q) + K(q) + D(q) q̇ = A(q) u

with M, C q̇, G from `dynamics_terms`, K from `elastic_force`, D from `damping_matrix`
and A from `actuation_matrix`; gdsmc's `forward_dynamics(plant, q, q̇, A u)` gives the
same q̈ (tests/test_soromox.py checks it against `robot.forward_dynamics`).

Actuation: gdsmc's controllers ask for any generalized force and invert A(q), so the
adapter takes only robots whose A(q) is square (as many actuator channels as strain
coordinates, e.g. SoRoMoX's default identity actuation: u is the generalized force on
each strain) and whose actuator efforts are the controls themselves (`DirectEffort`).
An under- or over-actuated robot, a velocity- or state-dependent effort model and a
floating base raise a `ValueError` at construction: there is no least-squares mapping,
because the sliding-mode law's guarantee needs the force it asks for.

No `admissible` set: a PCS rod has no configuration where its model stops being a rod
that can be stated from q alone (axial stretch σx ≤ 0 would be one, but SoRoMoX's
kinematics and dynamics stay finite through it); `simulate`'s generic divergence bound
still stops a run that blows up.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

try:
    import soromox
    from soromox.actuation.core import DirectEffort
except ImportError as err:  # pragma: no cover - exercised by the no-extra check
    raise ImportError(
        'gdsmc.plants.SoRoMoX needs the soromox package: pip install -e ".[soromox]" '
        "(or pip install soromox)"
    ) from err

from ..params import is_traced

__all__ = ["SoRoMoX"]


def _numpy_rules(method):
    """Run a call into SoRoMoX under NumPy's standard dtype and rank promotion, which its
    code relies on, whatever the caller set (gdsmc's tests run under strict promotion)."""

    @functools.wraps(method)
    def wrapped(*args, **kwargs):
        with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
            return method(*args, **kwargs)

    return wrapped


def _check_robot(robot) -> None:
    """The structural requirements of the adapter (static: safe under jit and vmap)."""
    if not isinstance(robot, soromox.SoftRobot):
        raise ValueError(f"SoRoMoX.robot must be a soromox SoftRobot, got {type(robot).__name__}")
    if robot.floating_base:
        raise ValueError(
            "SoRoMoX.robot must have a fixed base (floating_base=False): gdsmc's controllers "
            "need as many coordinates as velocities"
        )
    for index, actuator in enumerate(robot.actuators):
        if not isinstance(actuator.effort_model, DirectEffort):
            raise ValueError(
                f"SoRoMoX.robot.actuators[{index}] ({type(actuator).__name__}) has effort model "
                f"{type(actuator.effort_model).__name__}; the adapter needs DirectEffort "
                "(effort = control), so that the generalized force is A(q) u"
            )
    n, m = robot.num_velocities, robot.num_actuators
    if m != n:
        kind = "under" if m < n else "over"
        raise ValueError(
            f"SoRoMoX.robot has {m} actuator channels for {n} strain coordinates ({kind}-"
            "actuated); gdsmc's controllers need a square, invertible actuation matrix"
        )


class SoRoMoX(eqx.Module):
    """A SoRoMoX soft robot as a gdsmc `Plant` (see the module docstring for the model).

    **Arguments:**
    - `robot`: a fixed-base, fully actuated SoRoMoX `SoftRobot`, e.g.
      `soromox.PlanarPCS.from_links([...])` with its default identity actuation.

    The robot is a pytree: its parameters are leaves, so `jax.grad` reaches them through
    SoRoMoX's own parameter API (`robot.update_link_params(...)`), as `perturbed` does.
    """

    robot: soromox.SoftRobot

    @_numpy_rules
    def __check_init__(self):
        _check_robot(self.robot)
        if any(is_traced(leaf) for leaf in jax.tree_util.tree_leaves(self.robot)):
            return  # built inside jit or vmap (e.g. `perturbed`): the values are unknown
        A = np.asarray(self.robot.actuation_matrix(jnp.zeros(self.robot.num_coordinates)))
        if np.linalg.matrix_rank(A) < A.shape[0]:
            raise ValueError(
                f"SoRoMoX.robot's actuation matrix at q = 0 is singular (rank "
                f"{np.linalg.matrix_rank(A)} of {A.shape[0]}): gdsmc cannot invert it"
            )

    @property
    def num_coordinates(self) -> int:
        """n, the number of strain coordinates (and of actuator channels)."""
        return self.robot.num_velocities

    # --- the Plant protocol ---------------------------------------------------------------

    @_numpy_rules
    def mass_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]:
        """M(q), SoRoMoX's `inertia_matrix`."""
        return self.robot.inertia_matrix(q)

    @_numpy_rules
    def bias(self, q: Float[Array, " n"], qd: Float[Array, " n"]) -> Float[Array, " n"]:
        """C(q, q̇) q̇ + G(q) + K(q) + D(q) q̇: every term of SoRoMoX's forward dynamics but
        M q̈ and the actuation (`dynamics_terms`, `elastic_force`, `damping_matrix`)."""
        return self.mass_matrix_and_bias(q, qd)[1]

    @_numpy_rules
    def mass_matrix_and_bias(self, q: Float[Array, " n"], qd: Float[Array, " n"]):
        """(M(q), bias(q, q̇)) from one `dynamics_terms` call, as SoRoMoX's own forward
        dynamics takes them: what gdsmc's controllers and `forward_dynamics` call (one
        pass through the robot's kinematics for both; M equals `inertia_matrix` to
        rounding)."""
        r = self.robot
        M, Cqd, G = r.dynamics_terms(q, qd)
        return M, Cqd + G + r.elastic_force(q) + r.damping_matrix(q) @ qd

    @_numpy_rules
    def input_matrix(self, q: Float[Array, " n"]) -> Float[Array, "n n"]:
        """A(q), SoRoMoX's `actuation_matrix`: generalized forces A(q) u."""
        return self.robot.actuation_matrix(q)

    # --- Monte-Carlo conditions -----------------------------------------------------------

    @_numpy_rules
    def perturbed(self, key: PRNGKeyArray, rel: float) -> SoRoMoX:
        """The same robot with each link's density, stiffness matrix and damping matrix
        scaled by independent U[1 - rel, 1 + rel] factors (one factor per link and
        quantity; a matrix is scaled as a whole, keeping it symmetric positive
        semi-definite), through SoRoMoX's `update_link_params`, which refreshes the
        cached mass, stiffness and damping matrices. What `gdsmc.Conditions` draws for
        `uncertainty`. Works under `jit` and `vmap` (one robot per key)."""
        if not is_traced(rel) and not 0 <= float(rel) < 1:
            raise ValueError(f"SoRoMoX.perturbed: rel must be in [0, 1), got {rel}")
        link = self.robot.params.link
        n = link.density.shape[0]
        f = jax.random.uniform(key, (3, n), link.density.dtype, 1 - rel, 1 + rel)
        robot = self.robot.update_link_params(
            density=link.density * f[0],
            stiffness=link.stiffness * f[1][:, None, None],
            damping=link.damping * f[2][:, None, None],
        )
        return SoRoMoX(robot)

    # --- references and outputs -----------------------------------------------------------

    @_numpy_rules
    def configuration(self, strain) -> Float[Array, " n"]:
        """q for a desired backbone shape given as the full strain of every segment
        (num_segments, strain_dim): for a planar PCS, rows [κ (1/m), σx, σy] with
        σx = 1, σy = 0 unstretched and unsheared; q = B⁺ (ξ - ξ_ref) for SoRoMoX's strain
        basis B and reference strain ξ_ref. A strain the robot's `strain_selector` does
        not let it take (an inactive component away from its reference) is a
        `ValueError`."""
        r = self.robot
        xi = np.asarray(strain, dtype=float).reshape(-1)
        if xi.shape != np.shape(r.xi_ref):
            raise ValueError(
                f"SoRoMoX.configuration: strain must have {np.size(r.xi_ref)} entries "
                f"({r.num_segments} segments), got shape {np.shape(strain)}"
            )
        B, dxi = np.asarray(r.B_xi), xi - np.asarray(r.xi_ref)
        q = np.linalg.lstsq(B, dxi, rcond=None)[0]
        if not np.allclose(B @ q, dxi, rtol=1e-10, atol=1e-12):
            raise ValueError(
                "SoRoMoX.configuration: the strain asks for components the robot's "
                f"strain_selector keeps at their reference: {strain!r}"
            )
        return jnp.asarray(q)

    @_numpy_rules
    def bent(self, curvature) -> Float[Array, " n"]:
        """q for a planar PCS bent to `curvature` (one κ per segment, 1/m) and otherwise
        at its reference strain (unstretched, unsheared): the strain target of a
        constant-curvature-per-segment backbone, e.g. the reference
        `gdsmc.Step(jnp.zeros(n), plant.bent([5.0, -5.0]))`."""
        r = self.robot
        if not r.is_planar:
            raise ValueError("SoRoMoX.bent: curvature targets are for planar robots")
        kappa = np.asarray(curvature, dtype=float).reshape(-1)
        if kappa.shape != (r.num_segments,):
            raise ValueError(
                f"SoRoMoX.bent: curvature must have one entry per segment "
                f"({r.num_segments}), got {np.asarray(curvature).tolist()}"
            )
        strain = np.asarray(r.xi_ref, dtype=float).reshape(r.num_segments, -1).copy()
        strain[:, 0] = kappa
        return self.configuration(strain)

    @_numpy_rules
    def backbone(self, q: Float[Array, "*T n"], num: int = 50) -> Float[Array, "*T num 3"]:
        """Poses [θ, x, y] (planar; SoRoMoX's pose layout otherwise) at `num` points from
        base to tip, by SoRoMoX's `forward_kinematics_abscissa_batched`; `q` one
        configuration or a trajectory's (T, n)."""
        r = self.robot
        s = jnp.linspace(0.0, r.length, num)
        q = jnp.asarray(q)
        if q.ndim == 1:
            return r.forward_kinematics_abscissa_batched(q, s)
        return jax.vmap(lambda qi: r.forward_kinematics_abscissa_batched(qi, s))(q)

    @_numpy_rules
    def tip_poses(self, traj) -> Array:
        """The tip pose at every saved time of a gdsmc `Trajectory` (or of a (T, n) array of
        q), by SoRoMoX's `forward_kinematics` at s = the robot's length: (T, 3) rows
        [θ, x, y] for a planar robot."""
        q = traj.q if hasattr(traj, "q") else jnp.asarray(traj)
        r = self.robot
        return jax.vmap(lambda qi: r.forward_kinematics(qi, r.length))(q)
