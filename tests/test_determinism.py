"""Determinism: the same key and inputs give bit-identical closed loops.

- ``lj.simulate`` called twice (NMPC, measurement noise on, a non-nominal plant), and
  ``lj.monte_carlo`` called twice with the same key (NMPC and LRMPC: the LRMPC's repeat check is
  done there, on the program the chunk comparison compiles anyway, to keep the file under a minute);
- ``lj.monte_carlo`` with ``chunk_size=None`` (one vmapped call over all runs) against other chunk
  sizes: NMPC on 4 runs with ``chunk_size=2`` (even) and ``3`` (uneven: the last chunk is padded
  with copies of the last run), LRMPC on 3 runs with ``chunk_size=2`` (uneven). A different batch
  size is a different XLA program, so this checks that the batch size does not change any lane's
  arithmetic (reduction order, vectorisation).

Result: every trajectory field (states, inputs, measurements, errors, parameters, statuses,
iteration counts, summaries) is bit-identical (``np.array_equal``). The one exception is the
NMPC's reported cost ``info.value``: with a batch of 4 lanes it differs from the batch of 2 (or 1)
in the last bit (max |difference| 1.4e-17 on costs of ~0.01-1, seen on x86-64, JAX 0.10.2). The
cost is a diagnostic computed after the solve (e'Ve + r'Wr); XLA turns the batched quadratic forms
into one matrix product whose CPU kernel depends on the batch size (a 4-row product takes a
vectorised, fused multiply-add path, 1-2 rows a scalar one), which rounds differently. It does not
feed back into the loop (u and x stay bit-identical), and the library cannot pin XLA's kernel
choice without changing its code, so that field is compared to 1e-12 relative instead.
"""

import jax
import numpy as np
import pytest

import lrmpc_jax as lj

STEPS = 3
#: reported diagnostics whose last bit may depend on the batch size (see the module docstring)
ULP_FIELDS = {".info.value"}


@pytest.fixture(scope="module")
def setup():
    prob = lj.paper_problem(Np=3)  # a shorter horizon than the paper's 5: smaller programs, faster compiles
    ref = lj.case1_references(prob, STEPS)
    return prob, ref, {"NMPC": lj.NMPC(prob), "LRMPC": lj.LRMPC(prob)}


def _assert_bit_identical(a, b, ulp_fields=()):
    fa = jax.tree_util.tree_flatten_with_path(a)[0]
    fb = jax.tree_util.tree_flatten_with_path(b)[0]
    assert len(fa) == len(fb) and len(fa) > 0
    for (pa, x), (pb, y) in zip(fa, fb):
        name = jax.tree_util.keystr(pa)
        assert name == jax.tree_util.keystr(pb)
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, name
        if name in ulp_fields:
            np.testing.assert_allclose(x, y, rtol=1e-12, atol=0, err_msg=name)
        elif not np.array_equal(x, y, equal_nan=True):
            diff = np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))
            raise AssertionError(f"{name} not bit-identical: max |difference| = {diff:.3e}")


@pytest.mark.parametrize("name", ["NMPC"])
def test_simulate_twice_is_bit_identical(setup, name):
    prob, ref, ctrls = setup
    kw = dict(steps=STEPS, theta_plant=lj.theta_real(prob), noise_std=0.1)
    key = jax.random.PRNGKey(11)
    t1 = lj.simulate(ctrls[name], prob.x0, ref.u_ref, ref.y_ref, key=key, **kw)
    t2 = lj.simulate(ctrls[name], prob.x0, ref.u_ref, ref.y_ref, key=key, **kw)
    _assert_bit_identical(t1, t2)
    # the key does matter (the comparison above is not vacuous): another key, other noise
    t3 = lj.simulate(ctrls[name], prob.x0, ref.u_ref, ref.y_ref, key=jax.random.PRNGKey(12), **kw)
    assert not np.array_equal(np.asarray(t1.y), np.asarray(t3.y))


@pytest.mark.parametrize("name, n_runs, chunks", [("NMPC", 4, (2, 3)), ("LRMPC", 3, (2,))])
def test_monte_carlo_is_bit_identical_across_chunk_sizes(setup, name, n_runs, chunks):
    prob, ref, ctrls = setup
    key = jax.random.PRNGKey(5)
    kw = dict(n_runs=n_runs, steps=STEPS, u_ref=ref.u_ref, y_ref=ref.y_ref)
    whole = lj.monte_carlo(ctrls[name], key, chunk_size=None, **kw)
    _assert_bit_identical(whole, lj.monte_carlo(ctrls[name], key, chunk_size=None, **kw))  # same call twice
    assert np.asarray(whole.x).shape == (n_runs, STEPS + 1, prob.model.nx)
    # the runs differ from each other (different plants and noise), so equality below is per run
    assert len({np.asarray(whole.theta)[i].tobytes() for i in range(n_runs)}) == n_runs
    for chunk in chunks:
        _assert_bit_identical(whole, lj.monte_carlo(ctrls[name], key, chunk_size=chunk, **kw), ULP_FIELDS)
