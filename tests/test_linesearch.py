"""lj.golden_section against scipy.optimize.minimize_scalar(method='bounded').

Unimodal functions with the minimum inside the bracket and at either end
(flagged by at_lower / at_upper), smooth and non-smooth; under jit and vmap.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import lrmpc_jax as lj

INV_PHI = (np.sqrt(5.0) - 1.0) / 2.0

# name -> (jax function of (x, c), numpy twin)
FUNCS = {
    "quadratic": (lambda x, c: (x - c) ** 2, lambda x, c: (x - c) ** 2),
    "abs": (lambda x, c: jnp.abs(x - c), lambda x, c: abs(x - c)),
    "quartic_tilt": (lambda x, c: (x - c) ** 4 + 0.1 * (x - c) ** 2 + 3.0,
                     lambda x, c: (x - c) ** 4 + 0.1 * (x - c) ** 2 + 3.0),
    "exp_linear": (lambda x, c: jnp.exp(x) - jnp.exp(c) * x, lambda x, c: np.exp(x) - np.exp(c) * x),  # min at c
    "log_barrier": (lambda x, c: c * x - jnp.log(x), lambda x, c: c * x - np.log(x)),  # min at 1/c (x > 0)
}


def _minimiser(name, c):
    return 1.0 / c if name == "log_barrier" else c


CASES = [
    # name, lower, upper, c, where the minimum is: "inside" | "lower" | "upper"
    ("quadratic", -1.0, 3.0, 0.7, "inside"),
    ("quadratic", -1.0, 3.0, -2.0, "lower"),
    ("quadratic", -1.0, 3.0, 5.0, "upper"),
    ("abs", 0.0, 10.0, 3.3, "inside"),
    ("abs", 0.0, 10.0, -1.0, "lower"),
    ("abs", 0.0, 10.0, 12.0, "upper"),
    ("quartic_tilt", -5.0, 5.0, 1.234, "inside"),
    ("quartic_tilt", -5.0, 5.0, 7.0, "upper"),
    ("exp_linear", -3.0, 2.0, 0.5, "inside"),
    ("exp_linear", -3.0, 2.0, -4.0, "lower"),
    ("log_barrier", 0.05, 20.0, 0.3, "inside"),  # min at 3.33
    ("log_barrier", 0.05, 20.0, 0.01, "upper"),  # min at 100
    ("log_barrier", 0.05, 20.0, 50.0, "lower"),  # min at 0.02
]


@pytest.mark.parametrize("name, lo, hi, c, where", CASES, ids=[f"{c[0]}-{c[4]}-{i}" for i, c in enumerate(CASES)])
def test_golden_section_matches_scipy_bounded(name, lo, hi, c, where):
    f_j, f_n = FUNCS[name]
    res = lj.golden_section(lambda x: f_j(x, c), lo, hi, iterations=60)
    ref = scipy.optimize.minimize_scalar(lambda x: f_n(x, c), bounds=(lo, hi), method="bounded",
                                         options={"xatol": 1e-12})
    x = float(res.x)
    width = hi - lo
    assert lo <= x <= hi
    assert abs(x - ref.x) <= 1e-6 * width, (x, ref.x)
    assert float(res.f) <= ref.fun + 1e-12 * (1 + abs(ref.fun))  # at least as good as scipy
    np.testing.assert_allclose(float(res.f), f_n(x, c), rtol=1e-14)
    true_x = min(max(_minimiser(name, c), lo), hi)
    assert abs(x - true_x) <= 1e-6 * width
    assert bool(res.at_lower) == (where == "lower")
    assert bool(res.at_upper) == (where == "upper")
    if where == "lower":
        assert x == lo
    if where == "upper":
        assert x == hi
    # the final bracket is nested in [lo, hi] and contains the minimiser
    assert lo <= float(res.lower) <= float(res.upper) <= hi
    if where == "inside":
        # up to rounding: at a smooth minimum f is flat to ~sqrt(eps) relative, below
        # which the comparisons of f values cannot tell the sides apart
        slack = 1e-7 * width
        assert float(res.lower) - slack <= true_x <= float(res.upper) + slack
        assert float(res.upper) - float(res.lower) <= 1.01 * INV_PHI ** 60 * width


def test_default_iterations_accuracy_and_evaluation_count():
    res = lj.golden_section(lambda x: (x - 0.3) ** 2, 0.0, 1.0)  # 40 iterations
    assert abs(float(res.x) - 0.3) <= 2 * INV_PHI ** 40
    assert int(res.evaluations) == 40 + 2 + 2  # two interior points, the two ends, 40 shrinks


def test_given_end_values_are_used():
    res = lj.golden_section(lambda x: (x - 2.0) ** 2, 0.0, 1.0, f_lower=jnp.asarray(4.0), f_upper=jnp.asarray(1.0))
    assert float(res.x) == 1.0 and bool(res.at_upper) and not bool(res.at_lower)
    assert int(res.evaluations) == 40 + 2


def test_under_jit_and_vmap():
    """A batch of searches in lockstep equals the one-by-one results; flags are per element."""
    cs = jnp.array([-2.0, 0.1, 0.5, 0.9, 3.0])
    los = jnp.array([-1.0, 0.0, 0.0, 0.0, -1.0])
    his = jnp.array([1.0, 1.0, 1.0, 1.0, 2.0])

    @jax.jit
    def search(c, lo, hi):
        return lj.golden_section(lambda x: (x - c) ** 2 + 0.5 * jnp.abs(x - c), lo, hi, iterations=50)

    batched = jax.vmap(search)(cs, los, his)
    assert batched.x.shape == (5,)
    for k in range(5):
        one = search(cs[k], los[k], his[k])
        assert float(batched.x[k]) == pytest.approx(float(one.x), abs=1e-14)
        assert bool(batched.at_lower[k]) == bool(one.at_lower)
        assert bool(batched.at_upper[k]) == bool(one.at_upper)
        ref = scipy.optimize.minimize_scalar(lambda x: (x - float(cs[k])) ** 2 + 0.5 * abs(x - float(cs[k])),
                                             bounds=(float(los[k]), float(his[k])), method="bounded",
                                             options={"xatol": 1e-12})
        assert abs(float(batched.x[k]) - ref.x) <= 1e-6
    np.testing.assert_array_equal(np.asarray(batched.at_lower), [True, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(batched.at_upper), [False, False, False, False, True])


def test_vmap_over_function_parameters_through_closure():
    """vmap over a parameter of f itself (as the LRMPC does over lambda brackets)."""
    def search(a):
        return lj.golden_section(lambda x: jnp.cosh(a * (x - 1.0)), -4.0, 4.0, iterations=60).x

    a = jnp.linspace(0.5, 3.0, 6)
    xs = jax.vmap(search)(a)
    np.testing.assert_allclose(np.asarray(xs), 1.0, atol=1e-6)


def test_nan_values_are_never_selected():
    """A function that is NaN near one end: the search still returns a finite best point."""
    f = lambda x: jnp.where(x < 0.05, jnp.nan, (x - 0.6) ** 2)
    res = lj.golden_section(f, 0.0, 1.0, iterations=50)
    assert np.isfinite(float(res.f))
    assert abs(float(res.x) - 0.6) <= 1e-6
