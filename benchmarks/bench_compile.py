"""Time to first result: compile counts and wall time of each ``lrmpc`` command, cold and warm.

    python benchmarks/bench_compile.py [--smoke] [--repeats N] [--commands reproduce-quick,montecarlo,...]

Each command runs in a fresh process (``python -m lrmpc_jax.app.cli ...``), first
*cold* (an empty persistent-cache folder of its own) and then *warm* (the same
folder, filled by the cold run), ``--repeats`` times each. From every run: the
wall time of the process and the compile breakdown the command writes
(``compile_stats_<command>.json``: XLA programs, seconds compiling, tracing and
lowering, persistent-cache hits). Then the first
``simulate`` of each controller in a fresh process without any cache (compile +
one day of 144 samples). One JSON line per measurement (median over repeats).

``--smoke``: one small Monte-Carlo command and the first NMPC simulate of 3 samples.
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
with open(sys.argv[1], "w") as f:
    json.dump(n, f)
"""


def run_command(args, cache_dir, out_dir, tree=None):
    env = dict(os.environ, LRMPC_CACHE_DIR=cache_dir)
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
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))
    if args.smoke:
        commands, repeats, sims, steps = SMOKE_COMMANDS, 1, ["NMPC"], 3
    else:
        names = args.commands.split(",") if args.commands else list(COMMANDS)
        commands = {n: COMMANDS[n] for n in names}
        repeats, sims, steps = args.repeats, ["NMPC", "LRMPC", "RNMPC"], 144
    for name, cmd in commands.items():
        rows = {"cold": [], "warm": []}
        for _ in range(repeats):
            with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
                for mode in ("cold", "warm"):
                    rows[mode].append(run_command(cmd, cache, out, args.tree))
        for mode, runs in rows.items():
            walls = [w for w, _ in runs]
            last = runs[-1][1]
            em.emit(f"command_{mode}", walls, controller=name, implementation="lrmpc cli", unit="s",
                    command="lrmpc " + " ".join(cmd), tree=args.tree or ".", programs=last["programs"],
                    compile_s=float(np.median([s["compile_s"] for _, s in runs])), cache_hits=last["cache_hits"])
    for c in sims:
        vals = []
        for _ in range(repeats):
            env = dict(os.environ, LRMPC_CACHE_DIR="off")
            if args.tree:
                env["PYTHONPATH"] = os.path.abspath(args.tree)
            p = subprocess.run([sys.executable, "-c", FIRST_SIMULATE, c, str(steps)], capture_output=True, text=True,
                               timeout=900, env=env, cwd=args.tree or None)
            if p.returncode:
                raise RuntimeError(p.stderr[-3000:])
            vals.append(json.loads(p.stdout.strip().splitlines()[-1]))
        em.emit("first_simulate", [v["first_simulate_s"] for v in vals], controller=c, implementation="jax", unit="s",
                steps=steps, tree=args.tree or ".", import_s=float(np.median([v["import_s"] for v in vals])))


if __name__ == "__main__":
    main()
