"""Issue 7: time and memory of one gradient of the closed-loop objective vs the forward pass (JSON lines).

    python benchmarks/bench_tuning.py [--runs 100] [--steps 144] [--repeats 3] [--controller LRMPC|NMPC] [--smoke]

Lines (public API: ``lrmpc_jax.tuning.make_objective`` / ``params_from_weights``):

  tuning_forward            one forward pass of the ``--runs``-run, ``--steps``-sample
                            closed-loop tuning objective (s, median of ``--repeats`` after
                            the first call; ``first_call_s`` = compile + one run)
  tuning_value_and_grad     one value-and-gradient of the same objective
  tuning_grad_over_forward  their ratio of medians (target <= 10x)

``peak_rss_mb`` is the process's peak resident memory (``VmHWM``) after each.
``--smoke``: NMPC (unless ``--controller`` is given), 2 runs of 4 samples, 1 repeat.
"""

import argparse

import jax
from _common import CompileTimer, Emitter, add_smoke, peak_rss_mb, smoke_fields, time_call, timeit

import lrmpc_jax as lj
from lrmpc_jax.tuning import make_objective, params_from_weights


def main(argv=None):
    ap = add_smoke(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--runs", type=int, default=100)
    ap.add_argument("--steps", type=int, default=144)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--controller", default=None, choices=("LRMPC", "NMPC"), help="default LRMPC (--smoke: NMPC)")
    a = ap.parse_args(argv)
    if a.smoke:
        a.runs, a.steps, a.repeats = 2, 4, 1
    name = a.controller or ("NMPC" if a.smoke else "LRMPC")
    em = Emitter(common=smoke_fields(a))

    prob = lj.paper_problem()
    ctrl = lj.LRMPC(prob) if name == "LRMPC" else lj.NMPC(prob)
    loss, vg = make_objective(ctrl, jax.random.PRNGKey(0), n_runs=a.runs, steps=a.steps)
    p = params_from_weights(prob.V, prob.W)
    med = {}
    for label, f in (("forward", loss), ("value_and_grad", vg)):
        with CompileTimer() as ct:
            first, _ = time_call(f, p)
        ts = timeit(f, p, repeats=a.repeats, warmup=0)
        rec = em.emit(f"tuning_{label}", ts, controller=name, implementation="jax", unit="s", n_runs=a.runs,
                      steps=a.steps, first_call_s=first, compile_s=ct.seconds, peak_rss_mb=peak_rss_mb())
        med[label] = rec["median"]
    r = med["value_and_grad"] / med["forward"]
    em.emit("tuning_grad_over_forward", [r], controller=name, implementation="jax", unit="x", n_runs=a.runs,
            steps=a.steps, target=10.0, meets_target=bool(r <= 10.0))


if __name__ == "__main__":
    main()
