"""Gradient-based tuning of the MPC weights V, W through the closed loop (optax).

The closed-loop tracking cost of a batch of Monte-Carlo runs (drawn plants and
noise keys, fixed per call so the objective is deterministic)::

    L(V, W) = mean_runs mean_k [ (y_{k+1} - y_ref,k)^2 + rho (u_k - u_ref,k)^2 ]

is differentiated end to end: through RK4 and the jacfwd sensitivities, through
the box QPs (implicit differentiation on the final active set, see
:mod:`lrmpc_jax.qp`), through lambda* of the LRMPC (implicit function theorem on
dJ/dlambda = 0, or the constant lambda_min in the hard case, see
:mod:`lrmpc_jax.rrls`) and through the NMPC optimum (implicit function theorem,
:mod:`lrmpc_jax.solvers.implicit`). State/output (and input-rate) constraints are
supported for both: the LRMPC differentiates its QP on the final active set of
the tightened rows, the NMPC the KKT system of its final active set (active rows
as equalities, violated soft rows through their exact penalty); at a degenerate
active set (a row active with a zero multiplier) the gradient is one of the
one-sided ones. RNMPC is not differentiable (its min-max solution is non-smooth
in the data, and its constrained path has no derivatives) and is rejected.

Weights are parameterised positive: ``"log-diag"`` (V = diag(exp a), W = diag(exp b))
or ``"cholesky"`` (V = L L^T with L lower triangular, positive log-diagonal).
Only the ratio of V to W matters to the controller, so one weight direction is
flat; Adam copes with that.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .montecarlo import default_references, draw_parameters, noise_keys
from .problem import growth_extremes
from .simulate import simulate, simulate_core

__all__ = ["TuneResult", "weights_from_params", "params_from_weights", "with_weights", "closed_loop_objective",
    "make_objective", "tune", "write_tuning_outputs"]


class TuneResult(NamedTuple):
    """Attributes:
        ctrl: the controller with the tuned weights.
        V, W: [Np, Np] tuned weights.
        params: the final unconstrained parameters.
        history: dict of lists (iteration, loss, grad_norm, skipped, V_diag, W_diag).
        train_before, train_after, test_before, test_after: closed-loop objective values.
    """

    ctrl: Any
    V: Any
    W: Any
    params: Any
    history: dict
    train_before: float
    train_after: float
    test_before: float
    test_after: float


def weights_from_params(params, Np: int, parametrization: str = "log-diag"):
    """(V, W) from unconstrained parameters (see the module docstring)."""
    if parametrization == "log-diag":
        return jnp.diag(jnp.exp(params["V"])), jnp.diag(jnp.exp(params["W"]))
    if parametrization == "cholesky":
        def spd(p):
            L = jnp.tril(p, -1) + jnp.diag(jnp.exp(jnp.diag(p)))
            return L @ L.T
        return spd(params["V"]), spd(params["W"])
    raise ValueError(f"`parametrization` must be 'log-diag' or 'cholesky', got {parametrization!r}")


def params_from_weights(V, W, parametrization: str = "log-diag"):
    """Inverse of :func:`weights_from_params` (V, W SPD)."""
    V = np.asarray(V, np.float64)
    W = np.asarray(W, np.float64)
    if parametrization == "log-diag":
        return {"V": jnp.log(jnp.asarray(np.diag(V))), "W": jnp.log(jnp.asarray(np.diag(W)))}
    if parametrization == "cholesky":
        def par(M):
            L = np.linalg.cholesky(M)
            return jnp.asarray(np.tril(L, -1) + np.diag(np.log(np.diag(L))))
        return {"V": par(V), "W": par(W)}
    raise ValueError(f"`parametrization` must be 'log-diag' or 'cholesky', got {parametrization!r}")


def with_weights(ctrl, V, W):
    """A copy of ``ctrl`` whose problem has the weights V, W (traceable)."""
    return dataclasses.replace(ctrl, prob=dataclasses.replace(ctrl.prob, V=V, W=W))


def closed_loop_objective(ctrl, V, W, thetas, keys, x0, u_ref, y_ref, *, steps: int, rho=0.0, noise_std=0.1,
                          light=None, run_weights=None):
    """Mean over runs of the closed-loop tracking cost (differentiable in V, W).

    ``thetas``/``keys`` may be global arrays sharded over the runs (several devices or
    processes, see :mod:`lrmpc_jax.distributed`): the mean, and so the gradient, is then
    over all runs of all processes (XLA all-reduces it). ``run_weights`` ([n_runs], 0 or 1):
    the weighted mean, with weight-0 (padding) runs left out exactly.
    """
    c = with_weights(ctrl, V, W)

    def one(theta, k):
        tr = simulate_core(c, x0, u_ref, y_ref, theta, k, noise_std, steps=steps, light=light)
        return jnp.mean(tr.error ** 2) + rho * jnp.mean((tr.u - tr.u_ref) ** 2)

    costs = jax.vmap(one)(thetas, keys)
    if run_weights is None:
        return jnp.mean(costs)
    return jnp.sum(jnp.where(run_weights > 0, run_weights * costs, 0.0)) / jnp.sum(run_weights)


def _constrained_verified():
    """The controllers whose derivatives through state/output (and input-rate) constraints are
    implemented and checked against finite differences (tests/test_constrained_grads.py): the
    LRMPC (implicit differentiation of its QP on the final active set of the tightened rows) and
    the NMPC (implicit function theorem on the KKT system of its final active set,
    :func:`lrmpc_jax.solvers.implicit.implicit_kkt_argmin`)."""
    from .controllers.lrmpc import LRMPC
    from .controllers.nmpc import NMPC

    return (LRMPC, NMPC)


def _check_differentiable(ctrl):
    if not getattr(type(ctrl), "differentiable", False):
        raise ValueError(f"`ctrl` ({type(ctrl).__name__}) is not differentiable (its `differentiable` flag is "
                         "False; RNMPC's min-max solutions are non-smooth): tune NMPC or LRMPC")
    if ctrl.prob.constrained and not isinstance(ctrl, _constrained_verified()):
        raise ValueError(f"`ctrl` ({type(ctrl).__name__}): its gradients through state/output constraints are not "
                         "implemented (only NMPC's and LRMPC's are); tune the weights on the problem without them")


def _objective_impl(params, ctrl, thetas, keys, x0, u_ref, y_ref, rho, noise_std, run_weights=None, *, steps,
                    parametrization, light, mesh=None):
    V, W = weights_from_params(params, ctrl.prob.Np, parametrization)
    if mesh is None:
        return closed_loop_objective(ctrl, V, W, thetas, keys, x0, u_ref, y_ref, steps=steps, rho=rho,
                                     noise_std=noise_std, light=light, run_weights=run_weights)
    # runs sharded over the devices of every process: each device runs the one-device program on its
    # runs (shard_map; letting the SPMD partitioner split the closed loop's backward pass instead took
    # minutes to compile) and the weighted sums are all-reduced (psum): a mean over ALL runs.
    # check_vma=False: the solvers' loops start their carries from constants (device-invariant) that
    # the body makes device-varying; without the check, shard_map's transpose still psums the
    # cotangents of the replicated inputs (the gradient over all devices, tested against one device)
    from jax.sharding import PartitionSpec as P

    ax = mesh.axis_names[0]

    def local(c, th, ks, w, x0, u_ref, y_ref, rho, noise_std):
        n = jnp.sum(w)
        part = closed_loop_objective(c, c.prob.V, c.prob.W, th, ks, x0, u_ref, y_ref, steps=steps, rho=rho,
                                     noise_std=noise_std, light=light, run_weights=jnp.where(n > 0, w, 1.0))
        return jax.lax.psum(jnp.where(n > 0, part * n, 0.0), ax), jax.lax.psum(n, ax)

    c = with_weights(ctrl, V, W)
    total, count = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(ax), P(ax), P(ax), P(), P(), P(), P(), P()),
                                 out_specs=(P(), P()), check_vma=False)(c, thetas, keys, run_weights, x0, u_ref, y_ref,
                                                                        rho, noise_std)
    return total / count


def _shard_runs(thetas, keys):
    """With several devices (of one or several processes): the draws sharded over all of
    them (padded to a multiple of the device count with weight-0 copies of the last run),
    so each device computes its share and the mean/gradient is all-reduced; else as given."""
    from . import distributed
    from .montecarlo import _mesh

    mesh = _mesh()
    if mesh is None:
        return thetas, keys, None, None
    n, nd = thetas.shape[0], mesh.devices.size
    pad = -n % nd
    w = np.concatenate([np.ones(n), np.zeros(pad)])
    if pad:
        thetas = jnp.concatenate([thetas, jnp.repeat(thetas[-1:], pad, axis=0)])
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
    if distributed.is_multiprocess():
        return (distributed.shard_batch(thetas, mesh), distributed.shard_batch(keys, mesh),
                distributed.shard_batch(w, mesh), mesh)
    sh = distributed.run_sharding(mesh)
    return jax.device_put(thetas, sh), jax.device_put(keys, sh), jax.device_put(jnp.asarray(w), sh), mesh


_STATIC = ("steps", "parametrization", "light", "mesh")
_objective = jax.jit(_objective_impl, static_argnames=_STATIC)
_objective_vg = jax.jit(jax.value_and_grad(_objective_impl), static_argnames=_STATIC)


def make_objective(ctrl, key, *, n_runs=8, steps=144, spread=0.3, rho=0.0, noise_std=0.1, parametrization="log-diag",
                   references=None, light=None):
    """``loss(params)`` and ``value_and_grad(params)`` on fixed draws from ``key``.

    The draws are arguments of one module-level jitted function (not constants baked
    into a closure), so train and held-out objectives with the same number of runs
    share one compilation. With several devices or processes (``jax.distributed``) the
    runs are sharded over all of them and the loss and gradient are over all runs of all
    processes (the same on every process).
    """
    _check_differentiable(ctrl)
    prob = ctrl.prob
    weights_from_params(params_from_weights(prob.V, prob.W, parametrization), prob.Np, parametrization)
    thetas = draw_parameters(prob, key, n_runs, spread)
    keys = noise_keys(key, n_runs)
    ref = default_references(prob, steps) if references is None else references
    thetas, keys, run_weights, mesh = _shard_runs(thetas, keys)
    args = (ctrl, thetas, keys, prob.x0, jnp.asarray(ref[0]), jnp.asarray(ref[1]), jnp.asarray(rho, jnp.float64),
            jnp.asarray(noise_std, jnp.float64), run_weights)
    kw = dict(steps=steps, parametrization=parametrization, light=light, mesh=mesh)
    from .distributed import to_local

    def loss(params):  # to_local: under several processes, the replicated value as a local array
        return to_local(_objective(params, *args, **kw))

    def value_and_grad(params):
        return to_local(_objective_vg(params, *args, **kw))

    return loss, value_and_grad


def tune(ctrl, key, *, n_train: int = 8, n_test: int = 32, steps: int = 144, iterations: int = 30,
         learning_rate: float = 0.05, rho: float = 0.0, spread: float = 0.3, noise_std: float = 0.1,
         parametrization: str = "log-diag", optimizer: Optional[optax.GradientTransformation] = None,
         progress: bool = True, out: Optional[str] = None, references=None) -> TuneResult:
    """Tune V, W of an NMPC or LRMPC by gradient descent through the closed loop.

    Train and held-out Monte-Carlo draws come from independent keys derived from
    ``key``. Each iteration takes one optax step (Adam by default) on the
    training objective; a non-finite gradient is reported in the history and not
    applied. With ``out``, the history (CSV + JSON) and a plot of the loss curve
    are written there. ``references``: ``(u_ref, y_ref)`` sequences of length
    ``steps + Np`` (default: the problem's own ``prob.references``).

    Returns:
        :class:`TuneResult`.
    """
    _check_differentiable(ctrl)
    for name, v in (("n_train", n_train), ("n_test", n_test), ("steps", steps), ("iterations", iterations)):
        if not isinstance(v, (int, np.integer)) or v < (0 if name == "iterations" else 1):
            raise ValueError(f"`{name}` must be a positive integer, got {v!r}")
    from tqdm.auto import tqdm

    k_train, k_test = jax.random.split(key)
    loss_tr, vg_tr = make_objective(ctrl, k_train, n_runs=n_train, steps=steps, spread=spread, rho=rho,
                                    noise_std=noise_std, parametrization=parametrization, references=references)
    loss_te, _ = make_objective(ctrl, k_test, n_runs=n_test, steps=steps, spread=spread, rho=rho,
                                noise_std=noise_std, parametrization=parametrization, references=references)
    params = params_from_weights(ctrl.prob.V, ctrl.prob.W, parametrization)
    opt = optax.adam(learning_rate) if optimizer is None else optimizer
    state = opt.init(params)
    hist = {"iteration": [], "loss": [], "grad_norm": [], "skipped": [], "V_diag": [], "W_diag": []}
    test_before = float(loss_te(params))
    train_before = None
    bar = tqdm(range(iterations), desc="tune", disable=not progress)
    for it in bar:
        val, g = vg_tr(params)
        gn = float(optax.tree.norm(g))
        finite = bool(np.isfinite(float(val)) and np.isfinite(gn))
        if train_before is None:
            train_before = float(val)
        V, W = weights_from_params(params, ctrl.prob.Np, parametrization)
        hist["iteration"].append(it)
        hist["loss"].append(float(val))
        hist["grad_norm"].append(gn)
        hist["skipped"].append(not finite)
        hist["V_diag"].append(np.diag(np.asarray(V)).tolist())
        hist["W_diag"].append(np.diag(np.asarray(W)).tolist())
        if finite:
            updates, state = opt.update(g, state, params)
            params = optax.apply_updates(params, updates)
        bar.set_postfix(loss=f"{float(val):.4g}", skipped=sum(hist["skipped"]))
    # with other training and test sizes, the training loss comes from the gradient program (one
    # evaluation) instead of compiling a value-only program for the training draws as well
    train_after = float(loss_tr(params)) if n_train == n_test else float(vg_tr(params)[0])
    if train_before is None:
        train_before = train_after
    test_after = float(loss_te(params))
    V, W = weights_from_params(params, ctrl.prob.Np, parametrization)
    tuned = with_weights(ctrl, V, W)
    res = TuneResult(tuned, V, W, params, hist, train_before, train_after, test_before, test_after)
    if out is not None:
        write_tuning_outputs(res, ctrl, out, steps=steps, references=references)
    return res


def write_tuning_outputs(res: TuneResult, ctrl_before, out: str, *, steps: int = 144, references=None):
    """History CSV/JSON, loss-curve plot and a before/after tracking plot (on the
    fastest-growth corner of the box when the model gives its signs, else theta_nom;
    with ``references`` or the problem's default references)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out, exist_ok=True)
    h = res.history
    with open(os.path.join(out, "tune_history.csv"), "w", newline="") as f:
        w = csv.writer(f)
        Np = len(h["V_diag"][0]) if h["V_diag"] else 0
        w.writerow(["iteration", "loss", "grad_norm", "skipped"] + [f"V{i}" for i in range(Np)] + [f"W{i}" for i in range(Np)])
        for i in range(len(h["iteration"])):
            w.writerow([h["iteration"][i], h["loss"][i], h["grad_norm"][i], h["skipped"][i], *h["V_diag"][i], *h["W_diag"][i]])
    summary = {"train_before": res.train_before, "train_after": res.train_after, "test_before": res.test_before,
               "test_after": res.test_after, "V": np.asarray(res.V).tolist(), "W": np.asarray(res.W).tolist(),
               "iterations": len(h["iteration"]), "skipped_nonfinite": int(sum(h["skipped"]))}
    with open(os.path.join(out, "tune_summary.json"), "w") as f:
        json.dump(summary | {"history": h}, f, indent=2)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(h["iteration"], h["loss"], marker=".")
    ax.axhline(res.test_before, color="gray", ls=":", label="held-out before")
    ax.axhline(res.test_after, color="k", ls="--", label="held-out after")
    ax.set(xlabel="iteration", ylabel="closed-loop cost", title="tuning V, W by gradient")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "tune_loss.png"), dpi=120)
    plt.close(fig)
    prob = ctrl_before.prob
    u_ref, y_ref = (default_references(prob, steps) if references is None else references)[:2]
    theta_plot = growth_extremes(prob)[0] if prob.model.theta_increases_output is not None else prob.theta_nom
    fig, ax = plt.subplots(figsize=(7, 4))
    for label, c in (("before", ctrl_before), ("after", res.ctrl)):
        # the public, jitted closed loop: one program for both (op by op, each loop compiled its scan anew)
        tr = simulate(c, prob.x0, jnp.asarray(u_ref), jnp.asarray(y_ref), steps=steps, theta_plant=theta_plot,
                      key=jax.random.PRNGKey(0), noise_std=0.1)
        ax.plot(np.asarray(tr.t[1:]), np.asarray(jax.vmap(prob.model.output)(tr.x[1:])), label=label)
    t_ref = prob.Ts * np.arange(1, steps + 1)
    ax.plot(t_ref, np.asarray(y_ref[:steps]), "k--", label="reference")
    ax.set(xlabel="t", ylabel="output", title="tracking before/after tuning (fastest-growth plant)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "tune_tracking.png"), dpi=120)
    plt.close(fig)
    return summary
