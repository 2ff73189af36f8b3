"""Differentiable closed loop and lj.tune: gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax.montecarlo import draw_parameters, noise_keys
from lrmpc_jax.solvers.qp import solve_box_qp
from lrmpc_jax.tuning import make_objective, params_from_weights, weights_from_params

#: the closed loops of every objective here (samples, drawn plants): one shape, so that the LRMPC's
#: objective and its gradient compile once for the module (each compile costs a few seconds; the
#: shapes do not change what is checked). The one exception: the held-out set of the first tune run,
#: of another size on purpose (tune's path for different training and held-out sizes)
STEPS, RUNS = 12, 4


def _params(prob):
    # a point away from V = W = I so every weight matters differently
    p = params_from_weights(prob.V, prob.W)
    return {"V": p["V"] + 0.2 * jnp.arange(5) - 0.3, "W": p["W"] - 0.1 * jnp.arange(5)}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["NMPC", "LRMPC"])
def test_closed_loop_gradient_matches_central_differences(prob, kind):
    ctrl = lj.NMPC(prob) if kind == "NMPC" else lj.LRMPC(prob)
    loss, vg = make_objective(ctrl, jax.random.PRNGKey(7), n_runs=RUNS, steps=STEPS, rho=0.1)
    p = _params(prob)
    val, g = vg(p)
    assert np.isfinite(float(val))
    flat, unravel = jax.flatten_util.ravel_pytree(p)
    gflat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    h = 1e-5
    fd = np.array([(float(loss(unravel(flat.at[i].add(h)))) - float(loss(unravel(flat.at[i].add(-h))))) / (2 * h)
                   for i in range(flat.size)])
    scale = np.abs(fd).max()
    assert scale > 0
    np.testing.assert_allclose(gflat, fd, rtol=1e-4, atol=1e-4 * scale)


def test_objective_matches_separate_closed_loops(prob):
    """The tuning objective at the current weights equals the same cost computed from
    separate ``lj.simulate`` runs on the same draws and noise keys (another code path:
    one public simulate call per run, numpy averaging); another key gives other draws."""
    ctrl = lj.LRMPC(prob)
    key, n_runs, steps, rho = jax.random.PRNGKey(1), RUNS, STEPS, 0.1
    loss, _ = make_objective(ctrl, key, n_runs=n_runs, steps=steps, rho=rho)
    p = params_from_weights(prob.V, prob.W)
    thetas = draw_parameters(prob, key, n_runs, 0.3)
    keys = noise_keys(key, n_runs)
    ref = lj.case1_references(prob, steps=steps)
    costs = []
    for th, k in zip(np.asarray(thetas), keys):
        tr = lj.simulate(ctrl, prob.x0, ref.u_ref, ref.y_ref, steps=steps, theta_plant=th, key=k, noise_std=0.1)
        e, du = np.asarray(tr.error), np.asarray(tr.u) - np.asarray(tr.u_ref)
        costs.append(np.mean(e ** 2) + rho * np.mean(du ** 2))
    np.testing.assert_allclose(float(loss(p)), np.mean(costs), rtol=1e-12)
    other, _ = make_objective(ctrl, jax.random.PRNGKey(2), n_runs=n_runs, steps=steps, rho=rho)
    assert abs(float(other(p)) - float(loss(p))) > 1e-9 * abs(float(loss(p)))


def test_parametrizations_roundtrip(prob):
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 5))
    V = A @ A.T + np.eye(5)
    W = np.diag(rng.uniform(0.5, 2, 5))
    for par in ("log-diag", "cholesky"):
        Vi = V if par == "cholesky" else np.diag(np.diag(V))
        Vb, Wb = weights_from_params(params_from_weights(Vi, W, par), 5, par)
        np.testing.assert_allclose(Vb, Vi, rtol=1e-12)
        np.testing.assert_allclose(Wb, W, rtol=1e-12)
    with pytest.raises(ValueError, match="parametrization"):
        weights_from_params({"V": jnp.zeros(5), "W": jnp.zeros(5)}, 5, "bogus")


def test_qp_implicit_gradient_matches_unrolled_projected_gradient():
    """Our active-set QP (implicit on the final active set) vs jaxopt's ProjectedGradient unrolled."""
    from jaxopt import ProjectedGradient
    from jaxopt.projection import projection_box

    rng = np.random.default_rng(3)
    A = rng.normal(size=(4, 4))
    P = jnp.asarray(A @ A.T + 2 * np.eye(4))
    lo, hi = -0.5 * jnp.ones(4), 0.5 * jnp.ones(4)
    q0 = jnp.asarray(rng.normal(size=4) * 6)
    c = jnp.asarray(rng.normal(size=4))

    def ours(q):
        return c @ solve_box_qp(P, q, lo, hi).z

    def unrolled(q):
        pg = ProjectedGradient(fun=lambda z, q: 0.5 * z @ P @ z + q @ z, projection=projection_box,
                               maxiter=3000, tol=1e-14, implicit_diff=False, stepsize=1.0 / float(jnp.linalg.eigvalsh(P).max()))
        return c @ pg.run(jnp.zeros(4), hyperparams_proj=(lo, hi), q=q).params

    z_ours = solve_box_qp(P, q0, lo, hi).z
    assert bool(jnp.any(jnp.isclose(jnp.abs(z_ours), 0.5)))  # some bound active
    np.testing.assert_allclose(jax.grad(ours)(q0), jax.grad(unrolled)(q0), rtol=1e-6, atol=1e-8)


def test_tune_reduces_training_cost_and_reports_nonfinite(prob, tmp_path):
    key = jax.random.PRNGKey(2)
    # a held-out set of another size: tune then takes the final training loss from its gradient
    # program; it equals the training objective (value-only program) at the tuned weights
    res = lj.tune(lj.LRMPC(prob), key, n_train=RUNS, n_test=RUNS // 2, steps=STEPS, iterations=3,
                  learning_rate=1e-3, progress=False, out=str(tmp_path))
    assert len(res.history["loss"]) == 3 and not any(res.history["skipped"])
    assert res.train_after < res.train_before
    loss_tr, _ = make_objective(lj.LRMPC(prob), jax.random.split(key)[0], n_runs=RUNS, steps=STEPS)
    np.testing.assert_allclose(res.train_after, float(loss_tr(res.params)), rtol=1e-12)
    assert (tmp_path / "tune_history.csv").exists() and (tmp_path / "tune_loss.png").exists()
    np.testing.assert_array_less(0, np.linalg.eigvalsh(np.asarray(res.V)))
    # a NaN objective (rho = nan) is detected: every step skipped, weights unchanged
    bad = lj.tune(lj.LRMPC(prob), key, n_train=RUNS, n_test=RUNS, steps=STEPS, iterations=2,
                  rho=float("nan"), progress=False)
    assert all(bad.history["skipped"])
    np.testing.assert_allclose(bad.V, prob.V)


def test_tune_rejects_rnmpc_and_bad_options(prob):
    if hasattr(lj, "RNMPC"):
        with pytest.raises(ValueError, match="RNMPC"):
            lj.tune(lj.RNMPC(prob), jax.random.PRNGKey(0), iterations=1)
    with pytest.raises(ValueError, match="n_train"):
        lj.tune(lj.NMPC(prob), jax.random.PRNGKey(0), n_train=0)
