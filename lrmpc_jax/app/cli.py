"""Command line: ``lrmpc reproduce | cstr | montecarlo | tune | bench | demo``."""

from __future__ import annotations

import argparse
import sys


def _cmd_demo(args):
    """Run one NMPC closed loop at the paper's settings and write its plot."""
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    import lrmpc_jax as lj

    prob = lj.paper_problem()
    ref = lj.case1_references(prob, 144)
    traj = lj.simulate(lj.NMPC(prob), prob.x0, ref.u_ref, ref.y_ref, steps=144,
                       theta_plant=lj.theta_real(prob))
    os.makedirs(args.out, exist_ok=True)
    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(7, 5))
    ax[0].plot(traj.t[1:], traj.x[1:, 0], label="X (NMPC, theta_real)")
    ax[0].plot(traj.t[1:], traj.y_ref, "k--", label="X_ref")
    ax[0].legend()
    ax[0].set_ylabel("X")
    ax[1].step(traj.t[:-1], traj.u, where="post")
    ax[1].set_ylabel("D [1/d]")
    ax[1].set_xlabel("t [d]")
    path = os.path.join(args.out, "demo_nmpc.png")
    fig.savefig(path, dpi=120)
    print(f"mean |X - X_ref| = {float(np.mean(np.abs(traj.error))):.4f}; wrote {path}")


def _cmd_reproduce(args):
    from .reproduce import reproduce

    s = reproduce(out=args.out, runs=args.runs, quick=args.quick, seed=args.seed, progress=not args.no_progress)
    with open(f"{args.out}/report.md") as f:
        print(f.read())
    print(f"wrote figures, tables and summary.json to {args.out} in {s['total_wall_time_s']:.1f} s")


def _cmd_cstr(args):
    from .cstr_study import cstr_study

    s = cstr_study(out=args.out, steps=args.steps, progress=not args.no_progress)
    with open(f"{args.out}/cstr_report.md") as f:
        print(f.read())
    print(f"wrote the CSTR tables, figures and cstr_summary.json to {args.out} in {s['total_wall_time_s']:.1f} s")


_CTRL_CHOICES = ("nmpc", "lrmpc", "lrmpc-ellipsoid", "rnmpc", "rnmpc-vertices")


def make_controller(name, prob):
    """Controller from a command-line name (see ``_CTRL_CHOICES``)."""
    import lrmpc_jax as lj

    if name == "nmpc":
        return lj.NMPC(prob)
    if name == "lrmpc":
        return lj.LRMPC(prob)
    if name == "lrmpc-ellipsoid":
        return lj.LRMPC(prob, uncertainty="ellipsoid")
    if name == "rnmpc":
        return lj.RNMPC(prob)
    if name == "rnmpc-vertices":
        return lj.RNMPC(prob, scenarios="vertices")
    raise SystemExit(f"unknown controller {name!r}; choose from {', '.join(_CTRL_CHOICES)}")


def _cmd_montecarlo(args):
    import csv
    import json
    import os
    import time

    import matplotlib

    matplotlib.use("Agg")
    import jax
    import matplotlib.pyplot as plt
    import numpy as np
    from tqdm.auto import tqdm

    import lrmpc_jax as lj

    from .report import markdown_table

    main_process = _init_distributed(args)  # before anything touches a device
    prob = lj.paper_problem()
    names = [n.strip() for n in args.controllers.split(",") if n.strip()]
    ctrls = {n: make_controller(n, prob) for n in names}
    light = lj.day_night_light if args.light == "day-night" else None
    if main_process:
        os.makedirs(args.out, exist_ok=True)
    key = jax.random.PRNGKey(args.seed)
    results, summary = {}, {"settings": vars(args).copy()}
    summary["settings"].pop("func", None)
    for n in tqdm(names, desc="monte-carlo", unit="controller", disable=not main_process):
        t0 = time.perf_counter()
        study = os.path.join(args.out, "study", n)
        if not args.resume and main_process and os.path.isdir(study):
            import shutil

            shutil.rmtree(study)  # a fresh study (--resume continues it instead)
        if not args.resume and jax.process_count() > 1:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices("lrmpc montecarlo: study folder cleared")
        r = lj.monte_carlo(ctrls[n], key, n_runs=args.runs, spread=args.spread, steps=args.steps, light=light,
                           noise_std=args.noise, chunk_size="auto" if args.chunk_size is None else args.chunk_size,
                           integral_gain=args.integral_gain, out=study, resume=args.resume,
                           progress=main_process, fast_compile=args.fast_compile)
        jax.block_until_ready(r)
        results[n] = jax.device_get(r)
        summary[n] = lj.summarize(results[n]) | {"wall_time_s_incl_compile": time.perf_counter() - t0}
    if not main_process:
        return
    summary["settings"]["processes"] = jax.process_count()
    summary["settings"]["devices"] = len(jax.devices())
    with open(os.path.join(args.out, "montecarlo_runs.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["controller", "run"] + list(prob.model.theta_names) + ["mean_error", "rms_error", "max_abs_error",
                                                                         "failed_solves", "fallbacks",
                                                                         "unhealthy_plant_samples"])
        for n, r in results.items():
            for i in range(r.theta.shape[0]):
                w.writerow([n, i, *np.asarray(r.theta[i]).tolist(), float(r.mean_error[i]), float(r.rms_error[i]),
                            float(r.max_abs_error[i]), int(r.failures[i]), int(r.fallbacks[i]),
                            int(r.unhealthy[i])])
    table = markdown_table(
        ["controller", "runs", "mean of mean(e)", "std of mean(e)", "mean RMS", "max abs", "failed solves",
         "unhealthy plant runs (samples)", "time [s]"],
        [[n, s["n_runs"], s["mean_of_mean_error"], s["std_of_mean_error"], s["mean_rms_error"], s["max_abs_error"],
          f"{s['failed_solves']} / {s['total_solves']}", f"{s['unhealthy_runs']} ({s['unhealthy_samples']})",
          f"{s['wall_time_s_incl_compile']:.2f}"]
         for n, s in ((n, summary[n]) for n in names)])
    with open(os.path.join(args.out, "montecarlo.md"), "w") as f:
        f.write(table + "\n")
    with open(os.path.join(args.out, "montecarlo.json"), "w") as f:
        json.dump(summary, f, indent=2)
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    for n, r in results.items():
        e = np.asarray(r.error)
        t = np.asarray(r.t[0, 1:])
        axs[0].plot(t, np.median(e, 0), label=f"{n} median")
        axs[0].fill_between(t, np.percentile(e, 5, 0), np.percentile(e, 95, 0), alpha=0.2)
        axs[1].hist(np.asarray(r.mean_error), bins=30, alpha=0.5, label=n)
    axs[0].set(xlabel="t [d]", ylabel="X - X_ref", title="tracking error (median, 5-95 %)")
    axs[1].set(xlabel="per-run mean(X - X_ref)", ylabel="runs")
    axs[0].legend()
    axs[1].legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "montecarlo.png"), dpi=120)
    print(table)
    for n in names:
        s = summary[n]
        print(f"{n}: plant health: {s['unhealthy_runs']} of {s['n_runs']} runs unhealthy ({s['unhealthy_samples']} "
              f"samples non-finite, non-physical or a plant-solver failure); error statistics over the "
              f"{s['runs_in_statistics']} healthy runs")
    print(f"wrote montecarlo.md/.json/.png and montecarlo_runs.csv to {args.out}")


def _cmd_bench(args):
    import os

    from .bench import markdown, parse_only, pin_to_core, run_suite

    if args.pin_core is not None:
        pin_to_core(args.pin_core)
    try:
        parse_only(args.only)
    except ValueError as e:
        raise SystemExit(f"lrmpc bench: {e}") from None
    os.makedirs(args.out, exist_ok=True)
    jsonl = os.path.join(args.out, "bench.jsonl")
    md = os.path.join(args.out, "bench.md")
    recs = run_suite(quick=args.quick, only=args.only, jsonl=jsonl, progress=not args.no_progress, seed=args.seed,
                     smoke=args.smoke)
    text = markdown(recs)
    with open(md, "w") as f:
        f.write(text + "\n")
    print(text)
    print(f"wrote {md} and {jsonl}")


def _add_distributed_args(p):
    """--coordinator/--num-processes/--process-id (defaults: $LRMPC_COORDINATOR, ...)."""
    g = p.add_argument_group("several processes (jax.distributed; one per host or GPU)")
    g.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="address of process 0 (default $LRMPC_COORDINATOR; none: one process)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes ($LRMPC_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, default=None, help="this process, 0..N-1 ($LRMPC_PROCESS_ID)")
    g.add_argument("--cluster-auto", action="store_true",
                   help="let jax.distributed detect SLURM/Open MPI for what is not given")


def _init_distributed(args) -> bool:
    """Start jax.distributed when asked (flags or environment); True on the process that prints and writes."""
    from lrmpc_jax import distributed

    try:
        distributed.initialize(args.coordinator, args.num_processes, args.process_id, auto=args.cluster_auto)
    except ValueError as e:
        raise SystemExit(f"lrmpc {args.cmd}: {e}") from None
    return distributed.is_main_process()


def _cmd_tune(args):
    import json

    import jax

    import lrmpc_jax as lj

    main_process = _init_distributed(args)  # before anything touches a device
    prob = lj.paper_problem()
    ctrl = make_controller(args.controller, prob)
    res = lj.tune(ctrl, jax.random.PRNGKey(args.seed), n_train=args.train, n_test=args.test, steps=args.steps,
                  iterations=args.iterations, learning_rate=args.lr, rho=args.rho,
                  parametrization=args.parametrization, out=args.out if main_process else None,
                  progress=main_process)
    if not main_process:
        return
    import numpy as np

    print(json.dumps({"train_before": res.train_before, "train_after": res.train_after,
                      "test_before": res.test_before, "test_after": res.test_after,
                      "V_diag": np.diag(np.asarray(res.V)).round(4).tolist(),
                      "W_diag": np.diag(np.asarray(res.W)).round(4).tolist()}, indent=1))
    print(f"wrote tune_history.csv, tune_summary.json, tune_loss.png, tune_tracking.png to {args.out}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lrmpc", description="lrmpc_jax: linearized min-max robust MPC in JAX")
    sub = p.add_subparsers(dest="cmd")
    d = sub.add_parser("demo", help="one NMPC closed loop on the paper's problem, with its plot")
    d.add_argument("--out", default="results", help="output folder (default ./results)")
    d.set_defaults(func=_cmd_demo)
    r = sub.add_parser("reproduce", help="the paper's simulation study: figures 1-7, tables III-IV, summary.json")
    r.add_argument("--out", default="results", help="output folder (default ./results)")
    r.add_argument("--runs", type=int, default=100, help="Monte-Carlo runs (default 100)")
    r.add_argument("--quick", action="store_true", help="10 runs, fewer timing samples: well under a minute")
    r.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_reproduce)
    c = sub.add_parser("cstr", help="do-mpc's robust CSTR example with NMPC, RNMPC and LRMPC (tables, figures)")
    c.add_argument("--out", default="results/cstr", help="output folder (default results/cstr)")
    c.add_argument("--steps", type=int, default=50, help="closed-loop samples (default 50)")
    c.add_argument("--no-progress", action="store_true", help="no progress bar")
    c.set_defaults(func=_cmd_cstr)
    b = sub.add_parser("bench", help="benchmark suite: JAX against the scipy baseline (bench.md + bench.jsonl)")
    b.add_argument("--out", default="results", help="output folder for bench.md and bench.jsonl (default ./results)")
    b.add_argument("--quick", action="store_true", help="fewer repeats, states, runs and sizes (a few minutes)")
    b.add_argument("--smoke", action="store_true", help="tiny sizes, NMPC and LRMPC: checks that the suite runs")
    b.add_argument("--only", action="append", default=None,
                   help="comma-separated benchmarks (per_sample, closed_loop, monte_carlo, scaling_np, "
                        "scaling_ntheta, scaling_mc) and/or controllers (NMPC, RNMPC, LRMPC)")
    b.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.add_argument("--pin-core", type=int, default=None,
                   help="pin the process to this CPU core first (single-threaded XLA: lowest per-solve latency)")
    b.set_defaults(func=_cmd_bench)
    m = sub.add_parser("montecarlo", help="Monte-Carlo closed loops (one vmapped call per controller)")
    m.add_argument("--controllers", default="nmpc,lrmpc", help=f"comma list from {', '.join(_CTRL_CHOICES)}")
    m.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    m.add_argument("--spread", type=float, default=0.3, help="relative half-width of the parameter draws (0.3)")
    m.add_argument("--steps", type=int, default=144, help="samples per run (default 144 = 1 day)")
    m.add_argument("--noise", type=float, default=0.1, help="measurement noise std on X (default 0.1)")
    m.add_argument("--light", choices=("constant", "day-night"), default="constant", help="plant light profile")
    m.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    m.add_argument("--chunk-size", type=int, default=None,
                   help="runs per jitted call (default: auto, 250-run chunks above 250 runs)")
    m.add_argument("--integral-gain", type=float, default=0.0,
                   help="K_I (1/day) of the offset-free integral action (beyond the paper; default 0: off)")
    m.add_argument("--out", default="results/montecarlo",
                   help="output folder; the runs are stored there chunk by chunk (study/<controller>/)")
    m.add_argument("--fast-compile", action="store_true",
                   help="compile with XLA's faster-compiling CPU emitters: about 0.6x the compile time, 10-35%% "
                        "more run time per run (worth it below ~100 runs; see lrmpc_jax.compile_options)")
    m.add_argument("--resume", action="store_true",
                   help="continue the studies in --out (same settings), computing only the missing chunks; "
                        "without it they are started afresh")
    _add_distributed_args(m)
    m.set_defaults(func=_cmd_montecarlo)
    t = sub.add_parser("tune", help="tune the V/W weights by gradient through the closed loop (optax Adam)")
    t.add_argument("--controller", default="lrmpc", choices=("nmpc", "lrmpc", "lrmpc-ellipsoid"))
    t.add_argument("--iterations", type=int, default=30, help="optimiser steps (default 30)")
    t.add_argument("--train", type=int, default=8, help="training Monte-Carlo runs (default 8)")
    t.add_argument("--test", type=int, default=32, help="held-out Monte-Carlo runs (default 32)")
    t.add_argument("--steps", type=int, default=144, help="samples per run (default 144)")
    t.add_argument("--lr", type=float, default=0.05, help="Adam learning rate (default 0.05)")
    t.add_argument("--rho", type=float, default=0.0, help="weight of (D - D_ref)^2 in the objective (default 0)")
    t.add_argument("--parametrization", default="log-diag", choices=("log-diag", "cholesky"))
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", default="results/tune", help="output folder")
    _add_distributed_args(t)
    t.set_defaults(func=_cmd_tune)
    return p


_CACHE_OFF = ("off", "0", "none", "false", "no")


def default_cache_root() -> str:
    """The platform's usual per-user cache folder for lrmpc_jax.

    ``$XDG_CACHE_HOME/lrmpc_jax`` (default ``~/.cache/lrmpc_jax``) on Linux and other
    Unix systems, ``~/Library/Caches/lrmpc_jax`` on macOS, ``%LOCALAPPDATA%\\lrmpc_jax``
    on Windows."""
    import os

    if sys.platform == "darwin":
        base = os.path.expanduser("~/Library/Caches")
    elif os.name == "nt":
        base = os.environ.get("LOCALAPPDATA") or os.path.expanduser("~/AppData/Local")
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return os.path.join(base, "lrmpc_jax")


def compilation_cache_dir():
    """Where the command line keeps compiled programs, or ``None`` when the cache is off.

    ``LRMPC_CACHE_DIR`` overrides the root (:func:`default_cache_root`); ``LRMPC_CACHE_DIR=off``
    (or ``0``/``none``/``false``/``no``) turns the cache off. Under the root, one subfolder per
    version of lrmpc_jax, jax and jaxlib: a new version never reads another's entries (JAX's
    own cache keys also hash the program, the backend and the compiler version)."""
    import os

    env = os.environ.get("LRMPC_CACHE_DIR")
    if env is not None and env.strip().lower() in _CACHE_OFF + ("",):
        return None
    import jax
    import jaxlib

    from .. import __version__

    root = env or default_cache_root()
    return os.path.join(root, f"lrmpc_jax-{__version__}_jax-{jax.__version__}_jaxlib-{jaxlib.__version__}")


def _enable_compilation_cache():
    """Persist XLA compilations between command-line runs (on by default, see README).

    The library itself never turns the cache on; only the ``lrmpc`` command does. A
    cache folder that cannot be created or written leaves the run uncached (with a
    note on stderr) instead of failing it."""
    import os

    path = compilation_cache_dir()
    if path is None:
        return None
    try:
        os.makedirs(path, exist_ok=True)
        probe = os.path.join(path, f".probe-{os.getpid()}")
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as e:
        print(f"lrmpc: compilation cache off ({path} is not writable: {e})", file=sys.stderr)
        return None
    import jax

    try:
        jax.config.update("jax_compilation_cache_dir", path)
        # every program, however small: a command compiles a few dozen, most of them tiny
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    except Exception:  # an older/newer JAX without these options: run uncached
        return None
    from .. import program_store  # compiled programs themselves: a rerun skips tracing and lowering too

    if program_store.env_setting() is None:  # "off": no store; a folder: already on there (at import)
        try:
            program_store.enable(os.path.join(path, "programs"))
        except OSError as e:
            print(f"lrmpc: program store off ({e})", file=sys.stderr)
    return path


def _report_compiles(stats, args):
    """Print the compile count of this command and write it next to its results."""
    import json
    import os

    import jax

    if jax.process_index() != 0:  # several processes (jax.distributed): process 0 reports
        return
    snap = stats.snapshot()
    from .. import program_store
    from .gc_tuning import GCStats

    snap["gc"] = GCStats.start().snapshot()

    store = program_store.stats()
    snap["program_store"] = dict(store, folder=program_store.folder())
    out = getattr(args, "out", None)
    if out and os.path.isdir(out):
        with open(os.path.join(out, f"compile_stats_{args.cmd}.json"), "w") as f:
            json.dump(snap, f, indent=1)
    print(f"compiled {snap['programs']} XLA programs in {snap['compile_s']:.1f} s "
          f"(tracing {snap['trace_s']:.1f} s, lowering {snap['lower_s']:.1f} s; "
          f"{snap['cache_hits']} read from the persistent cache)", file=sys.stderr)
    if program_store.folder() is not None:
        print(f"program store: {store['loaded']} programs loaded ({store['load_s']:.1f} s), {store['stored']} stored, "
              f"{store['uncacheable']} calls not storable", file=sys.stderr)


def main(argv=None) -> int:
    import os

    p = build_parser()
    args = p.parse_args(argv)
    if not getattr(args, "cmd", None):
        p.print_help()
        return 0
    from .compile_stats import CompileStats
    from .gc_tuning import GCStats, tune_for_compiling

    stats = CompileStats.start()
    GCStats.start()
    if args.cmd != "bench" or os.environ.get("LRMPC_CACHE_DIR"):  # the benchmarks measure real compiles
        _enable_compilation_cache()
    tune_for_compiling()  # jax and lrmpc_jax are imported: never visit their objects again (gc_tuning)
    args.func(args)
    _report_compiles(stats, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
