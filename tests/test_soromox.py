"""gdsmc.plants.SoRoMoX: a SoRoMoX planar PCS soft robot as a gdsmc plant.

The truths: SoRoMoX's own state derivative (`robot.forward_dynamics`), the geometry of a
constant-curvature arc, the linearity of the rod's mass, elastic and damping forces in
its density, stiffness and damping, and central finite differences of the closed loop.
Small models (1-2 segments, 3 Gauss points) and one compiled solve per kind, so the
file stays cheap (CI installs the soromox extra, so nothing here is skipped there).
"""

import copy
import subprocess
import sys

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gdsmc

sx = pytest.importorskip("soromox", reason='needs the soromox extra: pip install -e ".[soromox]"')
from gdsmc.plants import SoRoMoX  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def numpy_rules():
    """SoRoMoX's own code needs NumPy's standard promotion (conftest.py sets strict); the
    adapter sets it for its own calls, this for the tests' direct calls into SoRoMoX."""
    with jax.numpy_dtype_promotion("standard"), jax.numpy_rank_promotion("allow"):
        yield


L, RADIUS, RHO, E, NU, ETA = 0.1, 0.01, 1070.0, 6e5, 0.45, 5e2


def robot(segments, selector=None, **kwargs):
    link = sx.LinkSpec.circular(
        length=L,
        radius=RADIUS,
        density=RHO,
        reference_strain=[0.0, 1.0, 0.0],
        young_modulus=E,
        poisson_ratio=NU,
        material_damping_coefficient=ETA,
    )
    return sx.PlanarPCS.from_links(
        [link] * segments,
        gravity=jnp.array([0.0, -9.81]),
        structure=sx.PlanarPCSStructure(num_gauss_points=3, strain_selector=selector),
        **kwargs,
    )


@pytest.fixture(scope="module")
def two():
    return SoRoMoX(robot(2))


@pytest.fixture(scope="module")
def one():
    return SoRoMoX(robot(1))


@pytest.fixture(scope="module")
def pcc():
    """Two segments, bending only (the piecewise-constant-curvature model)."""
    return SoRoMoX(robot(2, selector=jnp.array([True, False, False] * 2)))


def random_states(key, n, count):
    kq, kv, ku = jax.random.split(key, 3)
    scale = jnp.tile(jnp.array([8.0, 0.05, 0.05]), n // 3)  # κ (1/m), stretch, shear
    q = scale * jax.random.normal(kq, (count, n))
    qd = 10 * scale * jax.random.normal(kv, (count, n))
    u = jnp.tile(jnp.array([1e-3, 1.0, 1.0]), n // 3) * jax.random.normal(ku, (count, n))
    return q, qd, u


def test_acceleration_is_soromox_state_derivative(two):
    """gdsmc's forward_dynamics(plant, q, q̇, A(q) u) is SoRoMoX's own q̈ for input u."""
    r, n = two.robot, two.num_coordinates
    q, qd, u = random_states(jax.random.key(0), n, 8)

    @jax.jit
    @jax.vmap
    def both(q, qd, u):
        ours = gdsmc.forward_dynamics(two, q, qd, two.input_matrix(q) @ u)
        theirs = r.forward_dynamics(0.0, jnp.concatenate([q, qd]), (u,))
        return ours, theirs

    ours, theirs = both(q, qd, u)
    for i in range(q.shape[0]):
        np.testing.assert_allclose(theirs[i, :n], qd[i], rtol=1e-14)
        scale = np.max(np.abs(theirs[i, n:]))
        np.testing.assert_allclose(ours[i], theirs[i, n:], rtol=0, atol=1e-8 * scale)


def test_rejects_robots_it_cannot_control(one):
    with pytest.raises(ValueError, match="SoftRobot"):
        SoRoMoX(gdsmc.ContinuumArm())
    floating = copy.copy(one.robot)  # as SoRoMoX's own _fixed_base_robot_at_pose does
    object.__setattr__(floating, "floating_base", True)
    with pytest.raises(ValueError, match="floating_base"):
        SoRoMoX(floating)
    routing = sx.ThreadlikeRouting.linear(intercept=jnp.array([[0.0, 0.005, 0.0]]))
    thread = sx.ThreadlikeActuator.tendons(routing)  # one tendon: under-actuated
    with pytest.raises(ValueError, match="1 actuator channels for 3 strain coordinates"):
        SoRoMoX(robot(1, actuators=thread))


def test_configuration_from_backbone_shape(two, pcc):
    q = two.bent([5.0, -3.0])
    np.testing.assert_array_equal(np.asarray(q), [5.0, 0.0, 0.0, -3.0, 0.0, 0.0])
    np.testing.assert_allclose(two.robot.strain(q), [5.0, 1.0, 0.0, -3.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="one entry per segment"):
        two.bent([1.0, 2.0, 3.0])
    np.testing.assert_allclose(pcc.bent([4.0, 2.0]), [4.0, 2.0])
    with pytest.raises(ValueError, match="strain_selector"):
        pcc.configuration([[4.0, 1.1, 0.0], [2.0, 1.0, 0.0]])  # a stretch it cannot take


def arc_tip(kappa, length, theta0=np.pi / 2):
    """The tip of an unstretched constant-curvature arc from the origin along θ0."""
    theta = theta0 + kappa * length
    x = (np.sin(theta) - np.sin(theta0)) / kappa
    y = -(np.cos(theta) - np.cos(theta0)) / kappa
    return np.array([theta, x, y])


def test_tip_and_backbone_are_arcs(one, two):
    np.testing.assert_allclose(one.tip_poses(one.bent([5.0])[None])[0], arc_tip(5.0, L), atol=1e-12)
    backbone = np.asarray(one.backbone(one.bent([5.0]), num=11))
    for s, pose in zip(np.linspace(0, L, 11)[1:], backbone[1:], strict=True):
        np.testing.assert_allclose(pose, arc_tip(5.0, s), atol=1e-12)
    # two segments: the second arc starts where and how the first ends
    first = arc_tip(5.0, L)
    tip = np.asarray(two.tip_poses(two.bent([5.0, -3.0])[None])[0])
    rel = arc_tip(-3.0, L, theta0=first[0])
    np.testing.assert_allclose(tip, [rel[0], first[1] + rel[1], first[2] + rel[2]], atol=1e-12)


def test_perturbed_scales_each_link(two, one):
    """Density, stiffness and damping of each link scaled by factors in [1 - rel, 1 + rel]
    (read back through SoRoMoX's parameter API); one link: M, K q, D q̇ scale exactly."""
    rel = 0.2
    p = two.perturbed(jax.random.key(1), rel)
    a, b = two.robot.params.link, p.robot.params.link
    f_rho = np.asarray(b.density / a.density)
    f_k = np.asarray(b.stiffness[:, 0, 0] / a.stiffness[:, 0, 0])
    f_d = np.asarray(b.damping[:, 0, 0] / a.damping[:, 0, 0])
    for f in (f_rho, f_k, f_d):
        assert np.all((f >= 1 - rel) & (f <= 1 + rel)) and f[0] != f[1]
    assert len({*f_rho, *f_k, *f_d}) == 6  # independent factors
    np.testing.assert_allclose(b.stiffness, a.stiffness * f_k[:, None, None], rtol=1e-14)
    same = two.perturbed(jax.random.key(1), rel)
    np.testing.assert_array_equal(same.robot.params.link.density, b.density)

    q, qd, _ = random_states(jax.random.key(2), 3, 1)
    q, qd = q[0], qd[0]
    p1 = one.perturbed(jax.random.key(3), rel)
    f = [
        np.asarray(getattr(p1.robot.params.link, k) / getattr(one.robot.params.link, k))
        for k in ("density", "stiffness", "damping")
    ]

    def close(a, b):  # to rounding, relative to the largest entry
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * np.max(np.abs(b)))

    close(p1.mass_matrix(q), f[0][0] * one.mass_matrix(q))
    close(p1.robot.elastic_force(q), f[1][0, 0, 0] * one.robot.elastic_force(q))
    close(p1.robot.damping_matrix(q) @ qd, f[2][0, 0, 0] * one.robot.damping_matrix(q) @ qd)
    acc = gdsmc.forward_dynamics(one, q, qd, jnp.zeros(3))
    acc_p = gdsmc.forward_dynamics(p1, q, qd, jnp.zeros(3))
    assert np.max(np.abs(acc_p - acc)) > 1e-3 * np.max(np.abs(acc))
    with pytest.raises(ValueError, match="rel must be in"):
        one.perturbed(jax.random.key(0), 1.5)


# --- the closed loop: two segments, bending only --------------------------------------
# Fixed-step RK4 at 2 kHz (sample-and-hold control), not the default Rodas5P: its Jacobian
# of SoRoMoX's dynamics is most of a solve's compile time (benchmarks/README.md), and
# these tests compile a forward-mode solve (vmapped: the runs, their costs and the costs'
# jvps), a reverse-mode solve and a sweep. The loop's fastest mode (the boundary layer,
# 7.8 RATE) is inside RK4's stability at this step. Bending only: with stretch and shear
# (~100x stiffer than bending for their inertia) ±20% softer links beat these gains
# (experiments/soft_robot.py). A 0.75 s horizon: by its end the error has decayed below
# what the tip test resolves (at 0.5 s the tip angle was still 2.7e-5 rad off).

T1, DT = 0.75, 5e-4
TARGET = jnp.array([5.0, -3.0])  # κ per segment, 1/m (0.5 and -0.3 rad over 10 cm)
LAM, RATE = 20.0, 200.0
THETA = jnp.array([LAM, 1.0])
H = 1e-4  # the finite-difference step, relative to each gain


def controller(plant, theta):
    """λ = theta[0], and K per coordinate = theta[1] × RATE × φ × M_ii(0), so that the
    boundary layer's rates, the eigenvalues of RATE M⁻¹ diag(M) (0.53 and 7.8 × RATE
    here), are of the order of RATE on both segments although their inertias differ 20x;
    φ = 100, the initial |S| = λ |κ|, keeps the law off saturation."""
    phi = 100.0
    M0 = jnp.diag(plant.mass_matrix(jnp.zeros(plant.num_coordinates)))
    return gdsmc.SlidingModeController(lam=theta[0], K=theta[1] * RATE * phi * M0, phi=phi)


@pytest.fixture(scope="module")
def loop(pcc):
    """A step from the straight rod to the bend TARGET; `run(θ, adjoint)` the run and its
    tracking cost for θ = (λ, a factor on K)."""
    ref = gdsmc.Step(jnp.zeros(2), pcc.bent(TARGET))
    cost = gdsmc.TrackingCost()

    def run(theta, adjoint=None):
        traj = gdsmc.simulate(
            pcc, controller(pcc, theta), ref, T1, solver=gdsmc.FixedStep(DT), adjoint=adjoint
        )
        return traj, cost(traj, ref)

    return pcc, run


@pytest.fixture(scope="module")
def points(loop):
    """One vmapped forward-mode program (diffrax.ForwardMode) for the tracking test, the
    forward-mode gradient and the central differences: row i the run at thetas[i], its
    tracking cost and that cost's jvp along tangents[i]. Rows 0 and 1: THETA along e_λ
    and e_K (the gradient); rows 2-5: THETA + H THETA_i e_i, then THETA - H THETA_i e_i."""
    _, run = loop
    steps = H * jnp.diag(THETA)
    thetas = jnp.concatenate([THETA[None], THETA[None], THETA + steps, THETA - steps])
    tangents = jnp.concatenate([jnp.eye(2), jnp.zeros((4, 2))])

    def one(theta, tangent):
        forward = lambda th: run(th, diffrax.ForwardMode())  # noqa: E731
        (traj, cost), (_, dcost) = jax.jvp(forward, (theta,), (tangent,))
        return traj, cost, dcost

    return thetas, jax.jit(jax.vmap(one))(thetas, tangents)


def test_closed_loop_reaches_bending_target(loop, points):
    plant, _ = loop
    trajs, _, _ = points[1]
    traj = jax.tree.map(lambda a: a[0], trajs)
    assert bool(trajs.ok.all())
    np.testing.assert_allclose(traj.q[-1], TARGET, atol=1e-4 * 5)
    first = arc_tip(5.0, L)
    rel = arc_tip(-3.0, L, theta0=first[0])
    tip = np.asarray(plant.tip_poses(traj)[-1])
    np.testing.assert_allclose(tip, [rel[0], first[1] + rel[1], first[2] + rel[2]], atol=1e-5)
    np.testing.assert_allclose(np.max(np.abs(traj.e), axis=0), np.abs(TARGET))  # from straight


def test_gradients_match_finite_differences(loop, points):
    """jax.grad and forward mode of the tracking cost in θ = (λ, a factor on K) against
    central finite differences of the same solve."""
    _, run = loop
    thetas, (_, costs, dcosts) = points
    reverse = jax.jit(jax.grad(lambda th: run(th)[1]))(THETA)
    forward = dcosts[:2]
    h = thetas[2:4].diagonal() - THETA
    fd = np.asarray((costs[2:4] - costs[4:6]) / (2 * h))
    assert np.all(np.abs(fd) > 1e-3 * float(costs[0])), fd  # the gains matter
    np.testing.assert_allclose(reverse, fd, rtol=1e-5)
    np.testing.assert_allclose(forward, fd, rtol=1e-5)


def test_sweep_over_perturbed_materials(loop):
    """gdsmc.sweep on SoRoMoX robots with each link's density, stiffness and damping
    perturbed by ±20% (`perturbed`, through gdsmc.Conditions; the controller keeps the
    nominal model): every sample solves, and the samples differ."""
    plant, _ = loop
    ctrl = controller(plant, THETA)
    ref = gdsmc.Step(jnp.zeros(2), plant.bent(TARGET))
    res = gdsmc.sweep(
        plant,
        ctrl,
        ref,
        T1,
        n=4,
        key=jax.random.key(7),
        uncertainty=0.2,
        chunk=4,
        solver=gdsmc.FixedStep(DT),
        progress=False,
    )
    assert res.ok.all(), res.metrics
    cost = np.asarray(res.metrics["cost"])
    assert np.all(np.isfinite(cost)) and np.unique(cost).size == 4
    assert np.all(np.asarray(res.metrics["rms_error"]) < 5.0)


def test_import_without_soromox_says_how_to_install():
    """With soromox hidden, `import gdsmc` works and the adapter's ImportError says how to
    install the extra."""
    code = (
        "import sys; sys.modules['soromox'] = None\n"
        "import gdsmc, gdsmc.plants\n"
        "try:\n"
        "    gdsmc.plants.SoRoMoX\n"
        "except ImportError as e:\n"
        "    print('ERR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert 'ERR gdsmc.plants.SoRoMoX needs the soromox package: pip install -e ".[soromox]"' in (
        out.stdout
    )
