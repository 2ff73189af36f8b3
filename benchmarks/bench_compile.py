"""Time to first result: compile counts and wall time of each ``lrmpc`` command, cold and warm.

    python benchmarks/bench_compile.py [--smoke] [--repeats N] [--commands reproduce-quick,montecarlo,...]

Each command runs in a fresh process (``python -m lrmpc_jax.app.cli ...``), first
*cold* (an empty persistent-cache folder of its own) and then *warm* (the same
folder, filled by the cold run), ``--repeats`` times each. From every run: the
wall time of the process and the compile breakdown the command writes
(``compile_stats_<command>.json``: XLA programs, seconds compiling, tracing and
lowering, persistent-cache hits). Then the first
``simulate`` of each controller in a fresh process without any cache (compile +
one day of 144 samples), and the same in a second process whose program store
(:mod:`lrmpc_jax.program_store`) the first one filled. One JSON line per measurement
(median over repeats). Last, the per-call time of ``ctrl.solve`` with the program
store on against off (ratio per round, alternating in one process).

``--emitters``: instead, XLA's two CPU code generators side by side
(:mod:`lrmpc_jax.compile_options`): for each controller, in fresh processes, once
with XLA's default emitters and once with the fast-compiling ones everywhere
(``XLA_FLAGS``), alternating ``--repeats`` times: compile seconds and run time of
one closed loop (``simulate_core`` under ``jit``), of a Monte-Carlo batch
(``--runs`` runs, vmapped) and of one warm-started solve, plus the largest
difference of the trajectories between the two (rounding). One JSON line per
measurement and mode, and the ratios fast/default.

``--baseline TREE``: run the commands of TREE (e.g. a worktree of an older commit) and of this
checkout (or ``--tree``) alternately, round by round, and add the ratios now / baseline per round:
timings on a shared machine drift within minutes, so only side-by-side runs compare.

``--smoke``: one small Monte-Carlo command, the first NMPC simulate of 3 samples (cold, in a
process whose program store is empty, then from that store) and the ``--emitters`` comparison of
the NMPC (3 samples, 2 runs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from _common import Emitter, add_smoke, smoke_fields

COMMANDS = {
    "reproduce-quick": ["reproduce", "--quick", "--no-progress"],
    "reproduce": ["reproduce", "--no-progress"],
    "montecarlo": ["montecarlo", "--runs", "100"],
    "tune": ["tune", "--iterations", "3", "--train", "4", "--test", "8"],
    "cstr": ["cstr", "--no-progress"],
}
SMOKE_COMMANDS = {"montecarlo-small": ["montecarlo", "--runs", "2", "--steps", "3", "--controllers", "nmpc"]}

FIRST_SIMULATE = """
import time, sys
t0 = time.perf_counter()
import jax, lrmpc_jax as lj
prob = lj.paper_problem()
steps = int(sys.argv[2])
ref = lj.case1_references(prob, steps)
ctrl = {"NMPC": lj.NMPC, "LRMPC": lj.LRMPC, "RNMPC": lj.RNMPC}[sys.argv[1]](prob)
t1 = time.perf_counter()
tr = lj.simulate(ctrl, prob.x0, ref.u_ref, ref.y_ref, steps=steps, theta_plant=lj.theta_real(prob))
jax.block_until_ready(tr)
t2 = time.perf_counter()
import json
print(json.dumps({"import_s": t1 - t0, "first_simulate_s": t2 - t1}))
"""


#: per-call time of ``ctrl.solve`` with the program store off (jax.jit's dispatch) and on (a
#: stored executable, behind the store's key lookup), alternating, in one process
STORE_OVERHEAD = """
import json, sys, tempfile, time
import numpy as np, jax, lrmpc_jax as lj
from lrmpc_jax import program_store
prob = lj.paper_problem()
names, calls, rounds = sys.argv[1].split(","), int(sys.argv[2]), int(sys.argv[3])
store = tempfile.mkdtemp()
out = {}
for name in names:
    c = getattr(lj, name)(prob)
    x, u, y = np.asarray(prob.x0), np.full(prob.Np, 0.7), np.full(prob.Np, 25.0)
    med = {"off": [], "on": []}
    for _ in range(rounds):
        for mode in ("off", "on"):
            program_store.enable(store) if mode == "on" else program_store.disable()
            jax.block_until_ready(c.solve(x, u, y))
            ts = []
            for _ in range(calls):
                t = time.perf_counter()
                jax.block_until_ready(c.solve(x, u, y))
                ts.append(time.perf_counter() - t)
            med[mode].append(float(np.median(ts)))
    out[name] = med
print(json.dumps(out))
"""

#: the child process: counts compiles itself (so that it also measures an older checkout, ``--tree``)
CHILD = """
import json, sys, time
import jax.monitoring as mon
n = {"programs": 0, "compile_s": 0.0, "cache_hits": 0}
def on_duration(event, duration, **kw):
    if event == "/jax/core/compile/backend_compile_duration":
        n["programs"] += 1
        n["compile_s"] += duration
def on_event(event, **kw):
    if event == "/jax/compilation_cache/cache_hits":
        n["cache_hits"] += 1
mon.register_event_duration_secs_listener(on_duration)
mon.register_event_listener(on_event)
from lrmpc_jax.app import cli
t0 = time.perf_counter()
cli.main(sys.argv[2:])
n["command_s"] = time.perf_counter() - t0
try:  # programs loaded from the command's program store (absent in older checkouts)
    from lrmpc_jax import program_store
    n["store_loaded"] = program_store.stats()["loaded"]
except ImportError:
    n["store_loaded"] = None
with open(sys.argv[1], "w") as f:
    json.dump(n, f)
"""


#: the child of ``--emitters``: compile and run the three programs of one controller
EMITTERS_CHILD = """
import json, sys, time
from lrmpc_jax.compile_options import use_fast_compile, fast_compile_active
if sys.argv[2] == "fast":
    assert use_fast_compile(), "the fast emitters could not be set"
import jax, jax.numpy as jnp, numpy as np
import lrmpc_jax as lj
from lrmpc_jax.montecarlo import _run_batch, draw_parameters, noise_keys
from lrmpc_jax.simulate import simulate_core
name, steps, runs, reps = sys.argv[3], int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6])
prob = lj.paper_problem()
ref = lj.case1_references(prob, steps)
c = getattr(lj, name)(prob)
a = (prob.x0, ref.u_ref, ref.y_ref, lj.theta_real(prob), jax.random.PRNGKey(3))
sim = jax.jit(lambda x0, u, y, th, k: simulate_core(c, x0, u, y, th, k, 0.1, steps=steps))
th, ks = draw_parameters(prob, jax.random.PRNGKey(2), runs), noise_keys(jax.random.PRNGKey(2), runs)
mc = jax.jit(lambda th, ks: _run_batch(c, prob.x0, ref.u_ref, ref.y_ref, th, ks, 0.1, steps, None, "nonfinite"))
U, Y = ref.u_ref[:prob.Np], ref.y_ref[:prob.Np]
warm = c.init_warm(U)
solve = jax.jit(lambda x, u, y, w: c.solve_core(x, u, y, warm=w))
rec, arrays = {}, {}
for label, fn, args in (("simulate", sim, a), ("montecarlo", mc, (th, ks)), ("solve", solve, (prob.x0, U, Y, warm))):
    low = fn.lower(*args)
    t0 = time.perf_counter()
    exe = low.compile()
    rec[label + "_compile_s"] = time.perf_counter() - t0
    r = jax.block_until_ready(exe(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(exe(*args))
        ts.append(time.perf_counter() - t0)
    rec[label + "_run_s"] = float(np.median(ts))
    arrays[label] = np.asarray(r.x if hasattr(r, "x") else r.u)
np.savez(sys.argv[1], **arrays)
rec["fast_everywhere"] = fast_compile_active()
print(json.dumps(rec))
"""


def compare_emitters(em, names, steps, runs, repeats, reps, tree=None, smoke=False):
    """``--emitters``: default vs fast-compiling XLA emitters, fresh processes, alternating.
    ``smoke``: XLA's optimisation-level flags of this process stay (the test suite's no-opt
    flags, ``lrmpc_jax.compile_options.NO_OPT_FLAGS``: the smoke run checks that it runs)."""
    env = dict(os.environ, LRMPC_CACHE_DIR="off")
    env.pop("LRMPC_PROGRAM_STORE", None)  # only the command's own store (in its cache folder)
    kept = [f for f in env.pop("XLA_FLAGS", "").split()
            if smoke and ("optimization_level" in f or "expensive_passes" in f)]
    if kept:
        env["XLA_FLAGS"] = " ".join(kept)
    if tree:
        env["PYTHONPATH"] = os.path.abspath(tree)
    for name in names:
        rows = {"default": [], "fast": []}
        arrays = {}
        with tempfile.TemporaryDirectory() as d:
            for _ in range(repeats):
                for mode in ("default", "fast"):
                    path = os.path.join(d, f"{mode}.npz")
                    p = subprocess.run([sys.executable, "-c", EMITTERS_CHILD, path, mode, name, str(steps), str(runs),
                                        str(reps)], capture_output=True, text=True, timeout=1800, env=env,
                                       cwd=tree or None)
                    if p.returncode:
                        raise RuntimeError(p.stderr[-3000:])
                    rows[mode].append(json.loads(p.stdout.strip().splitlines()[-1]))
                    with np.load(path) as z:
                        arrays[mode] = {k: z[k] for k in z.files}
        diff = max(float(np.max(np.abs(arrays["fast"][k] - arrays["default"][k]))) for k in arrays["default"])
        for mode, rs in rows.items():
            for key in rs[0]:
                if not key.endswith("_s"):
                    continue
                em.emit(f"emitters_{key}", [r[key] for r in rs], controller=name, implementation=f"xla {mode} emitters",
                        unit="s", steps=steps, runs=runs, tree=tree or ".",
                        fast_everywhere=bool(rs[-1]["fast_everywhere"]))
        ratios = {key: float(np.median([r[key] for r in rows["fast"]]) / np.median([r[key] for r in rows["default"]]))
                  for key in rows["default"][0] if key.endswith("_s")}
        em.emit("emitters_ratio_fast_over_default", [ratios["simulate_compile_s"]], controller=name,
                implementation="jax", unit="ratio", steps=steps, runs=runs, ratios=ratios,
                max_abs_difference=diff, tree=tree or ".")


def run_command(args, cache_dir, out_dir, tree=None):
    env = dict(os.environ, LRMPC_CACHE_DIR=cache_dir)
    env.pop("LRMPC_PROGRAM_STORE", None)  # only the command's own store (in its cache folder)
    if tree:
        env["PYTHONPATH"] = os.path.abspath(tree) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    stats = os.path.join(out_dir, "bench_compile_child.json")
    cmd = [sys.executable, "-c", CHILD, stats, *args, "--out", out_dir]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800, cwd=tree or None)
    wall = time.perf_counter() - t0
    if p.returncode:
        raise RuntimeError(f"{' '.join(args)} failed:\n{p.stderr[-3000:]}")
    with open(stats) as f:
        return wall, json.load(f)


def main():
    ap = add_smoke(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    ap.add_argument("--repeats", type=int, default=2, help="cold/warm pairs per command (default 2)")
    ap.add_argument("--commands", default=None, help=f"comma list from {', '.join(COMMANDS)} (default: all)")
    ap.add_argument("--tree", default=None,
                    help="run the commands of another checkout of the project (e.g. an older commit's worktree)")
    ap.add_argument("--baseline", default=None,
                    help="another checkout run alternately with this one (or --tree), round by round: both rows and "
                         "the ratios now/baseline (this shared machine drifts within minutes: compare side by side)")
    ap.add_argument("--emitters", action="store_true",
                    help="compare XLA's default and fast-compiling CPU emitters (compile and run time) instead")
    ap.add_argument("--controllers", default="NMPC,LRMPC,RNMPC", help="with --emitters (default: all three)")
    ap.add_argument("--runs", type=int, default=100, help="Monte-Carlo runs of the --emitters batch (default 100)")
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))
    if args.smoke:  # the smoke run goes through both paths
        compare_emitters(em, ["NMPC"], 3, 2, 1, 2, args.tree, smoke=True)
    elif args.emitters:
        compare_emitters(em, args.controllers.split(","), 144, args.runs, args.repeats, 5, args.tree)
        return
    if args.smoke:
        commands, repeats, sims, steps = SMOKE_COMMANDS, 1, ["NMPC"], 3
    else:
        names = args.commands.split(",") if args.commands else list(COMMANDS)
        commands = {n: COMMANDS[n] for n in names}
        repeats, sims, steps = args.repeats, ["NMPC", "LRMPC", "RNMPC"], 144
    trees = [args.baseline, args.tree] if args.baseline else [args.tree]
    for name, cmd in commands.items():
        rows = {(t, mode): [] for t in trees for mode in ("cold", "warm")}
        for _ in range(repeats):
            for t in trees:  # alternating: baseline, then this checkout, every round
                with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
                    for mode in ("cold", "warm"):
                        rows[(t, mode)].append(run_command(cmd, cache, out, t))
        for (t, mode), runs in rows.items():
            walls = [w for w, _ in runs]
            last = runs[-1][1]
            em.emit(f"command_{mode}", walls, controller=name, implementation="lrmpc cli", unit="s",
                    command="lrmpc " + " ".join(cmd), tree=t or ".", programs=last["programs"],
                    compile_s=float(np.median([s["compile_s"] for _, s in runs])), cache_hits=last["cache_hits"],
                    store_loaded=last.get("store_loaded"), baseline=bool(args.baseline) and t == args.baseline)
        if args.baseline:
            for mode in ("cold", "warm"):
                new_w = [w for w, _ in rows[(args.tree, mode)]]
                old_w = [w for w, _ in rows[(args.baseline, mode)]]
                em.emit(f"command_{mode}_ratio_over_baseline", [a / b for a, b in zip(new_w, old_w, strict=True)],
                        controller=name, implementation="lrmpc cli", unit="ratio", command="lrmpc " + " ".join(cmd),
                        tree=args.tree or ".", baseline_tree=args.baseline,
                        median_s=float(np.median(new_w)), baseline_median_s=float(np.median(old_w)))
    if not args.tree:
        calls, rounds = (50, 2) if args.smoke else (400, 5)
        p = subprocess.run([sys.executable, "-c", STORE_OVERHEAD, ",".join(sims), str(calls), str(rounds)],
                           capture_output=True, text=True, timeout=900,
                           env={k: v for k, v in os.environ.items() if k != "LRMPC_PROGRAM_STORE"})
        if p.returncode:
            raise RuntimeError(p.stderr[-3000:])
        for c, med in json.loads(p.stdout.strip().splitlines()[-1]).items():
            em.emit("solve_per_call_store_on_over_off", [a / b for a, b in zip(med["on"], med["off"])], controller=c,
                    implementation="jax", unit="ratio", calls=calls, rounds=rounds,
                    off_median_s=float(np.median(med["off"])), on_median_s=float(np.median(med["on"])))
    for c in sims:
        if args.smoke and not args.tree:
            # smoke: two processes on one program store, the first cold (an empty store: it compiles
            # everything and writes the store), the second loading from it
            with tempfile.TemporaryDirectory() as store:
                env = dict(os.environ, LRMPC_CACHE_DIR="off", LRMPC_PROGRAM_STORE=store)
                cold = _first_simulate(c, steps, env)
                warm = _first_simulate(c, steps, env)
            em.emit("first_simulate", [cold["first_simulate_s"]], controller=c, implementation="jax", unit="s",
                    steps=steps, tree=".", import_s=cold["import_s"], program_store="empty (writes it)")
            em.emit("first_simulate_from_store", [warm["first_simulate_s"]], controller=c, implementation="jax",
                    unit="s", steps=steps, tree=".", import_s=warm["import_s"])
            continue
        vals = []
        for _ in range(repeats):
            env = dict(os.environ, LRMPC_CACHE_DIR="off")
            env.pop("LRMPC_PROGRAM_STORE", None)  # only the command's own store (in its cache folder)
            if args.tree:
                env["PYTHONPATH"] = os.path.abspath(args.tree)
            vals.append(_first_simulate(c, steps, env, cwd=args.tree or None))
        em.emit("first_simulate", [v["first_simulate_s"] for v in vals], controller=c, implementation="jax", unit="s",
                steps=steps, tree=args.tree or ".", import_s=float(np.median([v["import_s"] for v in vals])))
        if args.tree:  # an older checkout may have no program store
            continue
        stored = []
        for _ in range(repeats):  # a second process with the program store the first one filled
            with tempfile.TemporaryDirectory() as store:
                env = dict(os.environ, LRMPC_CACHE_DIR="off", LRMPC_PROGRAM_STORE=store)
                for _fill in range(2):
                    rec = _first_simulate(c, steps, env)
            stored.append(rec)
        em.emit("first_simulate_from_store", [v["first_simulate_s"] for v in stored], controller=c,
                implementation="jax", unit="s", steps=steps, tree=".",
                import_s=float(np.median([v["import_s"] for v in stored])))


def _first_simulate(controller, steps, env, cwd=None):
    """One fresh process running ``FIRST_SIMULATE``: its JSON record."""
    p = subprocess.run([sys.executable, "-c", FIRST_SIMULATE, controller, str(steps)], capture_output=True, text=True,
                       timeout=900, env=env, cwd=cwd)
    if p.returncode:
        raise RuntimeError(p.stderr[-3000:])
    return json.loads(p.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
