"""Derivatives through the *constrained* solves, against central finite differences.

The references are central differences of the same jitted functions (an independent
value: no derivative code of the package is involved), plus, for the QP, the closed form
of the active-set sensitivity in numpy. Every instance is checked to be non-degenerate
before its derivatives are compared (strict complementarity: active rows with clear
multipliers, inactive rows with clear slack), so the active set does not change under
the finite-difference step.

1. ``ineq_qp.solve_qp_core`` alone: forward (``jax.jacfwd``) Jacobians of z and of the
   multipliers with respect to P (symmetric perturbations), q, A, b, lo, hi, and the
   reverse-mode gradient (``jax.grad``) of a linear functional of them.
2. LRMPC with robustly tightened state constraints (the two-tank model of
   tests/test_mimo.py, x <= x_max): ``jax.grad`` of a weighted sum of the solved inputs
   with respect to the state and the output reference, at states where tightened rows
   are active: lambda* in the interior and in the hard case (lambda* = lambda_min^+), hard
   rows and soft rows (one violated, through its slack variable); the active tightened rows
   stay active on both sides of the step and the differences do not depend on the step.
3. NMPC with active state constraints (implicit function theorem on the KKT system of the final
   active set): ``jax.grad`` / ``jax.jacfwd`` with respect to the state, the references, the
   previous input, V, W, R, theta_nom and x_max at strictly complementary points (checked from
   the solution alone) with inputs on their bounds and active hard rows, violated soft rows and
   soft rows exactly at their bound; at a degenerate point the derivative is a one-sided one.
4. The closed-loop tuning objective (``make_objective``: the mean of ``tuning.closed_loop_objective``
   over drawn plants, with the log-diag weights of ``weights_from_params``) on the constrained
   LRMPC, a few steps, and ``make_objective`` / ``tune`` on the constrained LRMPC and NMPC
   (accepted now; RNMPC refused). The LRMPC's checks share their compiled programs (same shapes).
5. The soft weights are data: a new weight compiles no program, and d u / d x_soft of the NMPC
   and the LRMPC at violated soft rows match central differences.

Printed lines ``[fd] ...`` give the max relative error of each comparison (``-s``).
"""

import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import lrmpc_jax as lj
from lrmpc_jax import integrate
from lrmpc_jax.solvers.ineq_qp import solve_qp_core
from lrmpc_jax.tuning import (
    make_objective,
    params_from_weights,
    tune,
    weights_from_params,
    with_weights,
)

from . import test_mimo as T
from .helpers import random_ineq_qp

NP = T.NP
FD_H = 1e-6
RTOL = 1e-6


def _rel(ad, fd):
    """max |ad - fd| / max |fd| (the error relative to the derivative's scale)."""
    ad, fd = np.asarray(ad, float), np.asarray(fd, float)
    scale = np.abs(fd).max()
    assert scale > 0, "the finite-difference derivative is identically zero: nothing is tested"
    return float(np.abs(ad - fd).max() / scale)


def _report(name, ad, fd, rtol=RTOL):
    e = _rel(ad, fd)
    print(f"[fd] {name}: max rel err {e:.2e}")
    assert e <= rtol, f"{name}: AD and central FD differ by {e:.3e} (relative), AD={np.asarray(ad)}, FD={np.asarray(fd)}"
    return e


def _central(f, x, h=FD_H, sym=False):
    """Central differences of the array function f at the array x, one column per entry of x
    (``sym``: x is a symmetric matrix, perturbed by h (E_ij + E_ji) for i <= j, E_ii once)."""
    x = np.asarray(x, float)
    cols, idx = [], []
    if sym:
        n = x.shape[0]
        for i in range(n):
            for j in range(i, n):
                e = np.zeros_like(x)
                e[i, j] = e[j, i] = h
                cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
                idx.append((i, j))
    else:
        for i in np.ndindex(x.shape):
            e = np.zeros_like(x)
            e[i] = h
            cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
            idx.append(i)
    return np.stack(cols, axis=-1), idx


# ============================================================================ 1. the QP alone

QP_N, QP_M = 5, 7
QP_SEEDS = (1, 34, 47)  # instances with >= 2 active rows of A and >= 1 active bound, margins >= 0.05


def _random_qp(seed):
    return random_ineq_qp(np.random.default_rng(seed), QP_N, QP_M, p_shift=0.5)


def _qp_full(P, q, A, b, lo, hi):
    s = solve_qp_core(P, q, A, b, lo, hi)
    return jnp.concatenate([s.z, s.y, s.y_lo, s.y_hi]), s


def _qp_out(*args):
    return _qp_full(*args)[0]


@pytest.fixture(scope="module")
def qp_fns():
    full = jax.jit(_qp_full)
    jac = jax.jit(jax.jacfwd(_qp_out, argnums=(0, 1, 2, 3, 4, 5)))
    grad = jax.jit(jax.grad(lambda c, *a: c @ _qp_out(*a), argnums=(1, 2, 3, 4, 5, 6)))
    return full, jac, grad


@pytest.mark.parametrize("seed", QP_SEEDS)
def test_ineq_qp_derivatives_match_central_differences(qp_fns, seed):
    full, jac, grad = qp_fns
    P, q, A, b, lo, hi = _random_qp(seed)
    args = [jnp.asarray(a) for a in (P, q, A, b, lo, hi)]
    sol = full(*args)[1]
    assert bool(sol.converged) and float(sol.kkt_error) < 1e-12
    # non-degenerate: active rows have clear multipliers, inactive rows clear slack
    z = np.asarray(sol.z)
    C = np.vstack([A, np.eye(QP_N), -np.eye(QP_N)])
    d = np.concatenate([b, hi, -lo])
    u = np.concatenate([sol.y, sol.y_hi, sol.y_lo])
    act = np.concatenate([sol.active, sol.active_hi, sol.active_lo])
    slack = d - C @ z
    assert np.asarray(sol.active).sum() >= 2 and act[QP_M:].sum() >= 1 and act.sum() < QP_N
    assert np.all(u[act] > 5e-2) and np.all(slack[~act] > 5e-2) and np.all(np.abs(slack[act]) < 1e-12)

    J = [np.asarray(j) for j in jac(*args)]  # [n_out, *arg.shape] each

    def f_at(k):
        return lambda v: full(*[jnp.asarray(v) if t == k else a for t, a in enumerate(args)])[0]

    # P: symmetric perturbations (the QP depends on P's symmetric part; the columns of the
    # forward Jacobian combine as J_ij + J_ji, J_ii once)
    fdP, idx = _central(f_at(0), P, sym=True)
    adP = np.stack([J[0][:, i, j] + J[0][:, j, i] if i != j else J[0][:, i, i] for i, j in idx], axis=-1)
    errs = [_report(f"qp seed {seed} d(z, y)/dP (sym)", adP, fdP)]
    for k, name in ((1, "q"), (2, "A"), (3, "b"), (4, "lo"), (5, "hi")):
        fd, _ = _central(f_at(k), np.asarray(args[k]))
        ad = J[k].reshape(J[k].shape[0], -1)
        if np.abs(fd).max() == 0:  # lo/hi of an instance whose active bounds are all on the other side
            assert np.abs(ad).max() == 0, name
            continue
        errs.append(_report(f"qp seed {seed} d(z, y)/d{name}", ad, fd))

    # closed form of the active-set sensitivity: dz/dq = -(P^-1 - P^-1 N (N' P^-1 N)^-1 N' P^-1)
    N = C[act].T
    Pi = np.linalg.inv(P)
    dzdq = -(Pi - Pi @ N @ np.linalg.solve(N.T @ Pi @ N, N.T @ Pi))
    np.testing.assert_allclose(J[1][:QP_N], dzdq, rtol=1e-9, atol=1e-11)
    # the active rows of A matter: z moves with their b, the multipliers with q
    assert np.abs(J[3][:QP_N]).max() > 1e-2 and np.abs(J[1][QP_N:]).max() > 1e-2

    # reverse mode (the transposed KKT solve) of a linear functional c'(z, y, y_lo, y_hi)
    c = np.random.default_rng(100 + seed).normal(size=QP_N + QP_M + 2 * QP_N)
    G = [np.asarray(g) for g in grad(jnp.asarray(c), *args)]
    GP = np.array([G[0][i, j] + G[0][j, i] if i != j else G[0][i, i] for i, j in idx])
    errs.append(_report(f"qp seed {seed} grad c'(z, y) wrt P (sym)", GP, c @ fdP))
    for k, name in ((1, "q"), (2, "A"), (3, "b")):
        fd, _ = _central(f_at(k), np.asarray(args[k]))
        errs.append(_report(f"qp seed {seed} grad c'(z, y) wrt {name}", G[k].reshape(-1), c @ fd))
    print(f"[fd] qp seed {seed}: max rel err over all {max(errs):.2e}")


# ============================================================================ 2. LRMPC, tightened rows

#: (problem, T.CON_CASES index, lambda* in the hard case), all at x = [0.9, 1.0] with active tightened
#: rows; "soft": x_max soft (5 per unit), one of its rows violated (slack variable > 0), five active
LR_CASES = [("hard", 0, False), ("hard", 1, True), ("hard", 5, False), ("soft", 4, False)]


@pytest.fixture(scope="module")
def con_prob():
    return T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX)


def _lr_fns(prob):
    """The constrained LRMPC, a weighted sum of its inputs with its gradient, and the slack of
    the tightened rows h - G z at the solution (jitted once; the controller is an argument)."""
    wts = jnp.asarray(np.random.default_rng(0).normal(size=(NP, 2)))
    gamma = jnp.linalg.norm(prob.dtheta_max)

    def scalar(ctrl, x, y_ref, u_ref, u_prev):
        s = ctrl.solve_core(x, u_ref, y_ref, None, None, u_prev)
        (G, h), _, _ = ctrl.tightened_rows(x, u_ref, None, gamma)
        return jnp.sum(wts * s.u), (s, h - G @ (s.u - u_ref).reshape(-1))

    # one compilation: the value, its gradient and (aux) the solution and the slack
    return dict(ctrl=lj.LRMPC(prob), vg=jax.jit(jax.value_and_grad(scalar, argnums=(1, 2), has_aux=True)))


@pytest.fixture(scope="module")
def lr(con_prob):
    return _lr_fns(con_prob)


@pytest.fixture(scope="module")
def lr_soft():
    return _lr_fns(T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX, x_soft=[5.0, 5.0]))


@pytest.mark.parametrize("kind,k,hard", LR_CASES)
def test_lrmpc_gradient_through_active_tightened_rows(request, kind, k, hard):
    lr = request.getfixturevalue("lr" if kind == "hard" else "lr_soft")
    ctrl, vg = lr["ctrl"], lr["vg"]
    x, u_ref, y_ref, u_prev = (jnp.asarray(a) for a in T.CON_CASES[k])
    (_, (sol, sl)), (gx, gy) = vg(ctrl, x, y_ref, u_ref, u_prev)
    assert bool(sol.converged), int(sol.status)
    assert bool(sol.hard_case) == hard
    if not hard:  # lambda* clearly inside: the derivative goes through the Newton refinement of lambda*
        assert float(sol.lam) > 1.5 * float(sol.lam_min)
    sl = np.asarray(sl)
    active = np.abs(sl) <= 1e-9
    assert active.any()  # some robustly tightened row is active
    if kind == "hard":
        assert sl.min() >= -1e-9  # all hold
    else:
        assert sl.min() < -1e-3  # a soft row is violated: the derivative also goes through its slack variable
    name = f"lrmpc {kind} case {k} (hard case={hard})"

    val = lambda x_, y_: float(vg(ctrl, jnp.asarray(x_), jnp.asarray(y_), u_ref, u_prev)[0][0])
    fdx, _ = _central(lambda v: val(v, y_ref), x)
    fdy, _ = _central(lambda v: val(x, v), y_ref)
    e1 = _report(f"{name} d(w'u)/dx", gx, fdx)
    e2 = _report(f"{name} d(w'u)/dy_ref", np.asarray(gy).reshape(-1), fdy)
    # the finite differences do not depend on the step (no active-set change within it)
    fdx5, _ = _central(lambda v: val(v, y_ref), x, h=1e-5)
    assert _rel(fdx5, fdx) < 1e-6

    # non-degenerate and through the constraint: the active tightened rows stay active on both
    # sides of the step (their slack's central difference is 0), the inactive ones move
    fdS, _ = _central(lambda v: vg(ctrl, jnp.asarray(v), y_ref, u_ref, u_prev)[0][1][1], x)
    assert np.abs(fdS[active]).max() <= 1e-6 * np.abs(fdS).max()
    assert np.abs(fdS[~active]).max() > 1e-3
    print(f"[fd] {name}: max rel err {max(e1, e2):.2e}")


# ============================================================================ 3. NMPC with constraints


@pytest.fixture(scope="module")
def nmpc(con_prob):
    """The constrained NMPC at T.CON_CASES[0] as a function of the state: value, solution and gradient
    from the program of ``_nmpc_case_fns`` (the same constraint layout as the "hard" cases below:
    one compilation for both)."""
    x, u_ref, y_ref, u_prev = (jnp.asarray(a) for a in T.CON_CASES[0])
    _, vg_all, _ = _nmpc_case_fns()

    def vg(x_):
        (val, sol), grads = vg_all(con_prob, x_, u_ref, y_ref, u_prev)
        return (val, sol), grads[1]

    return x, vg


def test_constrained_nmpc_point_is_active_and_smooth(nmpc, con_prob):
    """The point of the gradient test below is a fair one: NMPC converges there with an active
    state row (x_max on a predicted state), and its inputs are smooth there (central differences
    with two steps agree), so a correct gradient exists."""
    x, vg = nmpc
    (_, sol), _ = vg(x)
    assert bool(sol.converged), int(sol.status)
    X = _predicted_states(con_prob, x, sol.u, *(jnp.asarray(a) for a in T.CON_CASES[0][1:]))
    assert np.abs(X - T.XMAX).min() <= 1e-8 and np.all(X <= T.XMAX + 1e-8)
    f = lambda v: float(vg(jnp.asarray(v))[0][0])
    fd6, _ = _central(f, x)
    fd5, _ = _central(f, x, h=1e-5)
    assert np.abs(fd6).max() > 1e-2 and _rel(fd5, fd6) < 1e-5


def _central_nmpc(f, x):
    """Central differences for the NMPC: the SQP stops at the rounding level of its cost, so at
    isolated points its solution is ~1e-11 off the smooth curve (a rounding-level fixed point of
    the iteration, reproduced by a warm-started re-solve), which a difference with step 1e-5 turns
    into a ~1e-6 error; the entrywise median over five steps (4e-5 to 2.5e-6, all far below the
    active sets' margins) discards such a step."""
    return np.median(np.stack([_central(f, x, h=h)[0] for h in (4e-5, 2e-5, 1e-5, 5e-6, 2.5e-6)]), axis=0)


def test_constrained_nmpc_gradient_matches_central_differences(nmpc):
    """``jax.grad`` of the constrained NMPC solve at the active point above (two inputs on their
    upper bound, five hard state rows active) against central differences. (Forward mode,
    ``jax.jacfwd``, of the same solver is the degenerate-set test's derivative below; a separate
    forward-mode program of this point cost ~9 CPU-s of compiling.)"""
    x, vg = nmpc
    g = np.asarray(vg(x)[1])
    fd = _central_nmpc(lambda v: float(vg(jnp.asarray(v))[0][0]), x)
    print(f"[fd] constrained NMPC: AD {g} vs FD {fd}")
    _report("constrained NMPC d(w'u)/dx", g, fd)


#: (name, soft weight of x_max (None: hard), T.CON_CASES index, (inputs on a bound, rows held as equalities,
#: violated soft rows)), all strictly complementary (checked)
NM_CASES = [
    ("hard, 2 bounds + 5 rows", None, 0, (2, 5, 0)),
    ("hard, 4 bounds + 1 row", None, 5, (4, 1, 0)),
    ("soft 0.3, 2 violated", 0.3, 1, (0, 0, 2)),
    ("soft 1.0, 3 bounds + 2 at bound + 3 violated", 1.0, 0, (3, 2, 3)),
]


def _compare_nmpc(name, ad, fd):
    """``_report``, except where the derivative vanishes (the differences are at the solver's
    noise level, < 1e-7: e.g. w.r.t. u_prev when the first inputs sit on their bounds, or w.r.t.
    x_max when its rows are all violated soft rows): then the derivative must vanish too."""
    ad, fd = np.asarray(ad).reshape(-1), np.asarray(fd).reshape(-1)
    if np.abs(fd).max() < 1e-7:
        assert np.abs(ad).max() < 1e-7, f"{name}: AD={ad}, FD={fd}"
        print(f"[fd] {name}: zero (|AD| {np.abs(ad).max():.1e}, |FD| {np.abs(fd).max():.1e})")
        return 0.0
    return _report(name, ad, fd)


@jax.jit
def _structure_data(prob, x, z, u_ref, y_ref, u_prev):
    """The predicted states at the inputs z, their Jacobian (``jax.jacfwd`` of ``integrate.rollout``)
    and the gradient of the tracking cost (``jax.grad``): no solver code; one program per layout."""

    def states(z_):
        return integrate.rollout(prob.model, x, z_.reshape(NP, 2), prob.w, prob.theta_nom, prob.Td,
                                 prob.n_sub)[0].reshape(-1)

    g = jax.grad(lambda z_: lj.controllers.nmpc.tracking_cost(prob, x, z_, u_ref, y_ref, None, None, u_prev))(z)
    return states(z), jax.jacfwd(states)(z), g


def _predicted_states(prob, x, u, u_ref, y_ref, u_prev):
    """The predicted states [Np, nx] at the inputs u (``integrate.rollout`` in the jitted
    :func:`_structure_data`: one program per layout, not an op-by-op rollout)."""
    z = jnp.asarray(u).reshape(-1)
    return np.asarray(_structure_data(prob, x, z, u_ref, y_ref, u_prev)[0]).reshape(NP, -1)


def _nmpc_structure(prob, x, u_ref, y_ref, u_prev, u, rho):
    """The active set of a constrained NMPC solution (x <= x_max rows only) from the solution alone
    (jax.jacfwd of integrate.rollout and jax.grad of the tracking cost, no solver code), with the
    least-squares multipliers of the rows at their bound; asserts strict complementarity (margins
    1e-3: free inputs off their bounds, bound and row multipliers clear of 0 (and of rho for a soft
    row at its bound), inactive rows with slack, violated rows clearly violated) and returns
    (inputs on a bound, rows at their bound, violated rows)."""
    z = np.asarray(u).reshape(-1)
    lo, hi = np.tile(prob.u_min, NP), np.tile(prob.u_max, NP)
    X, J, g = (np.asarray(a) for a in _structure_data(prob, x, jnp.asarray(z), u_ref, y_ref, u_prev))
    r = X - np.tile(T.XMAX, NP)
    m = 1e-3
    at_lo, at_hi = np.abs(z - lo) <= 1e-12, np.abs(z - hi) <= 1e-12
    free = ~(at_lo | at_hi)
    act, viol = np.abs(r) <= 1e-9, r > 1e-9
    assert np.all(np.minimum(z - lo, hi - z)[free] > m)
    assert np.all(r[~act & ~viol] < -m) and np.all(r[viol] > m)
    assert rho > 0 or not viol.any()
    g0 = g + J.T @ (rho * viol)
    mu = np.linalg.lstsq(J[act][:, free].T, -g0[free], rcond=None)[0]
    lam = rho * viol
    lam[act] = mu
    gl = g + J.T @ lam
    assert np.abs(gl[free]).max() <= 1e-8 * (1 + np.abs(g).max())  # a KKT point
    assert np.all(-gl[at_hi] > m) and np.all(gl[at_lo] > m)
    assert np.all(mu > m) and (rho == 0 or np.all(mu < rho - m))
    return int((~free).sum()), int(act.sum()), int(viol.sum())


@functools.cache
def _nmpc_case_fns():
    """Value and value-and-gradient (w.r.t. the problem data, x, u_ref, y_ref, u_prev) of a
    weighted sum of the inputs of the constrained NMPC (one jitted function for every case: the
    problem is an argument, so cases with one constraint layout share a compilation)."""
    wts = jnp.asarray(np.random.default_rng(2).normal(size=(NP, 2)))

    def scalar(p, x, u_ref, y_ref, u_prev):
        s = lj.NMPC(p).solve_core(x, u_ref, y_ref, None, None, u_prev)
        return jnp.sum(wts * s.u), s

    vg = jax.jit(jax.value_and_grad(scalar, argnums=(0, 1, 2, 3, 4), has_aux=True))
    # the values for the differences come from the same program (one compilation per layout, not two)
    return (lambda *a: vg(*a)[0][0]), vg, wts


@pytest.mark.parametrize("name,rho,k,expect", NM_CASES, ids=[c[0] for c in NM_CASES])
def test_constrained_nmpc_gradients_through_active_sets(name, rho, k, expect):
    """``jax.grad`` of the constrained NMPC w.r.t. the state, the references, the previous input,
    the weights V, W, R (diagonals), theta_nom and the bound x_max, against central differences,
    at strictly complementary points with: inputs on their bounds together with active hard state
    rows; violated soft rows (their exact penalty rho g_i in the cost); soft rows exactly at their
    bound (equalities, multiplier in (0, rho)) with violated ones and inputs on a bound."""
    import dataclasses

    prob = T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX, **({} if rho is None else {"x_soft": [rho, rho]}))
    val, vg, _ = _nmpc_case_fns()
    x, u_ref, y_ref, u_prev = (jnp.asarray(a) for a in T.CON_CASES[k])
    (_, sol), (gp, gx, gu, gy, gup) = vg(prob, x, u_ref, y_ref, u_prev)
    assert bool(sol.converged), int(sol.status)
    assert _nmpc_structure(prob, x, u_ref, y_ref, u_prev, sol.u, 0.0 if rho is None else rho) == expect

    args = dict(p=prob, x=x, u_ref=u_ref, y_ref=y_ref, u_prev=u_prev)
    f_at = lambda key: lambda v: float(val(*(args | {key: jnp.asarray(v)}).values()))
    errs = []
    for key, g in (("x", gx), ("u_ref", gu), ("y_ref", gy), ("u_prev", gup)):
        errs.append(_compare_nmpc(f"nmpc {name} d(w'u)/d{key}", g, _central_nmpc(f_at(key), args[key])))
    for fld in ("V", "W", "R", "theta_nom", "x_max"):
        M = np.asarray(getattr(prob, fld))
        diag = M.ndim == 2

        def f(v, fld=fld, M=M, diag=diag):
            P = M + np.diag(v - np.diag(M)) if diag else v
            return float(val(dataclasses.replace(prob, **{fld: jnp.asarray(P)}), x, u_ref, y_ref, u_prev))

        ad = np.asarray(getattr(gp, fld))
        errs.append(_compare_nmpc(f"nmpc {name} d(w'u)/d{fld}", np.diag(ad) if diag else ad,
                                  _central_nmpc(f, np.diag(M) if diag else M)))
    print(f"[fd] nmpc {name}: max rel err over all {max(errs):.2e}")


def test_constrained_nmpc_degenerate_active_set_gives_a_one_sided_derivative():
    """A degenerate solution (the input-rate row u_{k+1} - u_k >= du_min weakly active together
    with the bound u_{k+1} >= 0, so the solution has a kink in u_prev): the derivative is finite
    and equals one of the two one-sided differences, not their average."""
    prob = T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX, du_min=[-0.1, -0.1], du_max=[0.1, 0.1])
    x, u_ref, y_ref, u_prev = (jnp.asarray(a) for a in T.CON_CASES[5])
    u_fn = lambda v: lj.NMPC(prob).solve_core(x, u_ref, y_ref, None, None, v).u.reshape(-1)
    jac = jax.jit(jax.jacfwd(lambda v: (u_fn(v),) * 2, has_aux=True))  # one program: Jacobian and (aux) inputs
    u_of = lambda v: jac(v)[1]
    Jad, z = (np.asarray(a) for a in jac(u_prev))
    assert z[3] == 0.0 and abs(z[1] - z[3] - 0.1) < 1e-12  # on the bound and on the rate row at once
    assert np.all(np.isfinite(Jad))
    h = 1e-5
    e = jnp.asarray([0.0, h])
    right = (np.asarray(u_of(u_prev + e)) - z) / h
    left = (z - np.asarray(u_of(u_prev - e))) / h
    assert np.abs(right - left).max() > 0.5  # a kink
    err = min(np.abs(Jad[:, 1] - right).max(), np.abs(Jad[:, 1] - left).max())
    print(f"[fd] degenerate NMPC: AD vs the nearer one-sided difference {err:.2e}")
    assert err < 1e-5


# ============================================================================ 4. the closed-loop objective

CL_STEPS, CL_RUNS = 4, 2
#: the tuning checks of the NMPC: 2 samples, 1 drawn plant (the NMPC's closed loop runs longest)
TUNE_STEPS, TUNE_RUNS = 2, 1


def _tuning_case(con_prob, kind, steps):
    """The constrained problem started at x0 = [0.9, 1.0] (active state rows at the first sample),
    its controller, constant references of ``steps`` samples and a start point p0 away from the
    problem's weights."""
    import dataclasses

    prob = dataclasses.replace(con_prob, x0=jnp.asarray([0.9, 1.0]))
    ctrl = lj.NMPC(prob) if kind == "NMPC" else lj.LRMPC(prob)
    u_r = jnp.tile(jnp.asarray([0.35, 0.23]), (steps + NP, 1))
    y_r = jnp.tile(jnp.asarray([1.5, 1.6]), (steps + NP, 1))
    p0 = params_from_weights(prob.V, prob.W)
    p0 = {"V": p0["V"] + 0.1 * jnp.arange(2 * NP) - 0.3, "W": p0["W"] - 0.05 * jnp.arange(2 * NP)}
    return prob, ctrl, u_r, y_r, p0


def _first_solve_has_active_rows(request, kind, ctrl, prob, u_r, y_r, p0):
    """At the weights p0 the first sample's solve (the controller sees x0, u_prev = u_ref[0]) has
    active state rows: predicted states on x_max (NMPC) or robustly tightened rows (LRMPC)."""
    V, W = weights_from_params(p0, NP)
    if kind == "NMPC":  # the programs of the case tests (this layout; the weights are data)
        (_, s0), _ = _nmpc_case_fns()[1](with_weights(ctrl, V, W).prob, prob.x0, u_r[:NP], y_r[:NP], u_r[0])
        X = _predicted_states(prob, prob.x0, s0.u, u_r[:NP], y_r[:NP], u_r[0])
        assert np.abs(X - T.XMAX).min() <= 1e-8 and np.all(X <= T.XMAX + 1e-8)
    else:
        (_, (s1, sl)), _ = request.getfixturevalue("lr")["vg"](with_weights(ctrl, V, W), prob.x0, y_r[:NP],
                                                                u_r[:NP], u_r[0])
        sl = np.asarray(sl)
        assert bool(s1.converged) and np.sum(np.abs(sl) <= 1e-9) >= 1 and sl.min() >= -1e-9


def test_closed_loop_objective_gradient_constrained_lrmpc(request, con_prob):
    """d/d(log V, log W) of the tuning objective (``make_objective``: the mean of
    ``closed_loop_objective`` over the drawn plants, with the log-diag weights) on the constrained
    LRMPC, 4 samples x 2 drawn plants, against central differences in every coordinate; the first
    sample's solve has active tightened rows at these weights. (The program is the one the LRMPC
    case of the next test tunes with: the same shapes.)"""
    prob, ctrl, u_r, y_r, p0 = _tuning_case(con_prob, "LRMPC", CL_STEPS)
    # noise_std = 0: the controller sees x0 at sample 0 (u_prev = u_ref[0]); check its tightened rows
    _first_solve_has_active_rows(request, "LRMPC", ctrl, prob, u_r, y_r, p0)
    _, vg = make_objective(ctrl, jax.random.PRNGKey(3), n_runs=CL_RUNS, steps=CL_STEPS, rho=0.1, noise_std=0.0,
                           references=(u_r, y_r))
    val, g = vg(p0)  # one compilation for the value and the gradient
    assert np.isfinite(float(val))
    flat, unravel = jax.flatten_util.ravel_pytree(p0)
    gflat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    h = 1e-5
    fd = np.array([(float(vg(unravel(flat.at[i].add(h)))[0]) - float(vg(unravel(flat.at[i].add(-h)))[0])) / (2 * h)
                   for i in range(flat.size)])
    _report("closed loop d objective / d(log V, log W), constrained LRMPC", gflat, fd, rtol=1e-6)
    np.testing.assert_allclose(gflat, fd, rtol=1e-4, atol=1e-7 * np.abs(fd).max())


@pytest.mark.parametrize("kind", ["LRMPC", "NMPC"])
def test_tune_constrained_problem_and_its_gradient(request, con_prob, kind):
    """``tune`` / ``make_objective`` accept the constrained LRMPC and NMPC (their constrained
    derivatives are the ones verified above): two tuning iterations run with finite gradients, and
    the objective's gradient (d/d(log V, log W); NMPC: one drawn plant, 2 samples, LRMPC: the shapes
    of the test above, so its programs are shared; the first solve has active state rows) matches
    central differences along 3 random directions."""
    steps, runs = (TUNE_STEPS, TUNE_RUNS) if kind == "NMPC" else (CL_STEPS, CL_RUNS)
    prob, ctrl, u_r, y_r, p0 = _tuning_case(con_prob, kind, steps)
    kw = dict(steps=steps, rho=0.1, noise_std=0.0, references=(u_r, y_r))
    key = jax.random.PRNGKey(5)
    loss, vg = make_objective(ctrl, key, n_runs=runs, **kw)
    _first_solve_has_active_rows(request, kind, ctrl, prob, u_r, y_r, p0)

    val, g = vg(p0)
    assert np.isfinite(float(val))
    flat, unravel = jax.flatten_util.ravel_pytree(p0)
    gflat = np.asarray(jax.flatten_util.ravel_pytree(g)[0])
    # directional derivatives along 3 random directions (the cost of a full coordinate sweep
    # is 16 directions of closed-loop solves)
    D = np.random.default_rng(7).normal(size=(3, flat.size))
    fd = np.array([_central_nmpc(lambda t, d=d: float(loss(unravel(flat + t[0] * jnp.asarray(d)))), np.zeros(1))[0]
                   for d in D])
    _report(f"tune objective d/d(log V, log W) along 3 directions, constrained {kind}", D @ gflat, fd)

    res = tune(ctrl, key, n_train=runs, n_test=runs, iterations=2, learning_rate=1e-2, progress=False, **kw)
    assert len(res.history["loss"]) == 2 and not any(res.history["skipped"])
    assert all(np.isfinite(res.history["grad_norm"])) and min(res.history["grad_norm"]) > 0
    assert np.isfinite(res.train_after) and np.isfinite(res.test_after)


def test_tuning_refuses_rnmpc_on_constrained_problems(con_prob):
    """What stays refused: the RNMPC (not differentiable, and its constrained min-max path has no
    derivatives), constrained or not, with an error that names it, before anything is compiled."""
    assert lj.NMPC.differentiable and lj.LRMPC.differentiable and not lj.RNMPC.differentiable
    ctrl = lj.RNMPC(con_prob)
    with pytest.raises(ValueError, match="RNMPC.*not differentiable"):
        make_objective(ctrl, jax.random.PRNGKey(0), n_runs=1, steps=2)
    with pytest.raises(ValueError, match="RNMPC.*not differentiable"):
        tune(ctrl, jax.random.PRNGKey(0), n_train=1, n_test=1, steps=2, iterations=1, progress=False)


# ============================================================================ 5. the soft weights are data


def test_soft_weights_are_data_one_program_and_their_derivatives():
    """``x_soft`` is an argument of the compiled programs, not part of the static layout: a problem
    that differs only in its weights compiles nothing new and gives another solution; and the
    inputs' derivatives with respect to the weights (NMPC: the implicit KKT system with the
    violated rows' prices differentiated; LRMPC) match central differences at a point with
    violated soft rows (T.CON_CASES[1], weight 0.3: the "soft 0.3, 2 violated" case above)."""
    from lrmpc_jax.app.compile_stats import CompileStats

    x, u_ref, y_ref, u_prev = (jnp.asarray(a) for a in T.CON_CASES[1])
    base = T.make(R=np.diag([0.5, 0.3]), x_max=T.XMAX, x_soft=[0.3, 0.3])
    other = base.replace(x_soft=[1.0, 1.0])
    assert base.constraint_layout == other.constraint_layout == (("x", 0, 1, True), ("x", 1, 1, True))
    stats = CompileStats.start()
    for kind in (lj.NMPC, lj.LRMPC):
        s0 = kind(base).solve(x, u_ref, y_ref, u_prev=u_prev)
        n0 = stats.programs
        s1 = kind(other).solve(x, u_ref, y_ref, u_prev=u_prev)
        assert stats.programs == n0, f"{kind.__name__}: a new soft weight compiled {stats.programs - n0} programs"
        assert bool(s0.converged) and bool(s1.converged)
        assert np.abs(np.asarray(s1.u) - np.asarray(s0.u)).max() > 1e-6  # the weight is used, not a stale one

        def u_of(rho, kind=kind):
            return kind(base.replace(x_soft=rho)).solve_core(x, u_ref, y_ref, None, None, u_prev).u.reshape(-1)

        rho0 = np.array([0.3, 0.3])
        # one program: the Jacobian and (aux) the inputs, whose values the differences use
        jac = jax.jit(jax.jacfwd(lambda r: (u_of(r),) * 2, has_aux=True))
        ad = np.asarray(jac(jnp.asarray(rho0))[0])
        f = lambda r: jac(jnp.asarray(r))[1]
        fd = _central_nmpc(f, rho0) if kind is lj.NMPC else _central(f, rho0, h=1e-6)[0]
        _report(f"{kind.__name__} d u / d x_soft", ad, fd, rtol=1e-5)
