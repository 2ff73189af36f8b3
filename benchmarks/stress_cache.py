"""Stress of the persistent compilation cache as the command line uses it: can XLA crash in it?

    python benchmarks/stress_cache.py [--smoke] [--rounds 30] [--concurrent 4] [--commands mc,reproduce-quick]

``lrmpc`` keeps compiled programs in a per-user cache folder by default. This
script runs ``--rounds`` command-line runs that share ONE cache folder, alternating
cold (the folder emptied first) and warm (the folder as the previous run left it),
cycling through the commands; then ``--concurrent`` runs started at the same time on
the same folder (half of them on an emptied folder, racing to write the same
entries), twice. Every process's exit status is recorded: a negative status is a
signal (a crash inside XLA would show as SIGSEGV / SIGABRT). One JSON line per
phase and a final summary line with the number of crashes and failures.

``--smoke``: 2 rounds (cold, warm) and one trial of 2 concurrent runs on an emptied folder, of a tiny
Monte-Carlo command (the NMPC, 2 runs of 3 samples): every phase's code, 4 processes.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

from _common import Emitter, add_smoke, smoke_fields

COMMANDS = {
    "mc": ["montecarlo", "--runs", "20", "--controllers", "nmpc,lrmpc,rnmpc"],
    "tune": ["tune", "--iterations", "2", "--train", "2", "--test", "4", "--steps", "48"],
    "reproduce-quick": ["reproduce", "--quick", "--no-progress"],
    "tiny": ["montecarlo", "--runs", "2", "--steps", "3", "--controllers", "nmpc"],
}


def start(args, cache, out):
    env = dict(os.environ, LRMPC_CACHE_DIR=cache)
    env.pop("LRMPC_PROGRAM_STORE", None)  # only the command's own store (in its cache folder)
    return subprocess.Popen([sys.executable, "-m", "lrmpc_jax.app.cli", *args, "--out", out], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def finish(p, timeout=1800):
    try:
        _, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        _, err = p.communicate()
        return "timeout", err
    return p.returncode, err


def empty(path):
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path, exist_ok=True)


def main():
    ap = add_smoke(argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    ap.add_argument("--rounds", type=int, default=30, help="sequential runs, alternating cold and warm (default 30)")
    ap.add_argument("--concurrent", type=int, default=4, help="runs started together on one folder (default 4)")
    ap.add_argument("--commands", default="mc,reproduce-quick", help=f"comma list from {', '.join(COMMANDS)}")
    args = ap.parse_args()
    em = Emitter(common=smoke_fields(args))
    names = ["tiny"] if args.smoke else args.commands.split(",")
    rounds, conc = (2, 2) if args.smoke else (args.rounds, args.concurrent)
    bad = []
    with tempfile.TemporaryDirectory() as root:
        cache = os.path.join(root, "cache")
        empty(cache)
        for i in range(rounds):
            name = names[(i // 2) % len(names)]
            mode = "cold" if i % 2 == 0 else "warm"
            if mode == "cold":
                empty(cache)
            out = tempfile.mkdtemp(dir=root)
            t0 = time.perf_counter()
            rc, err = finish(start(COMMANDS[name], cache, out))
            em.record("cache_round", round=i, command=name, mode=mode, returncode=rc,
                      wall_s=time.perf_counter() - t0, cache_files=sum(len(f) for _, _, f in os.walk(cache)))
            if rc != 0:
                bad.append({"phase": f"round {i}", "command": name, "returncode": rc, "stderr": err[-2000:]})
        for trial in range(1 if args.smoke else 2):
            if trial == 0:
                empty(cache)  # all racing to write the same entries
            procs = [(names[j % len(names)], start(COMMANDS[names[j % len(names)]], cache, tempfile.mkdtemp(dir=root)))
                     for j in range(conc)]
            t0 = time.perf_counter()
            rcs = []
            for name, p in procs:
                rc, err = finish(p)
                rcs.append(rc)
                if rc != 0:
                    bad.append({"phase": f"concurrent {trial}", "command": name, "returncode": rc,
                                "stderr": err[-2000:]})
            em.record("cache_concurrent", trial=trial, start="empty" if trial == 0 else "filled", processes=conc,
                      returncodes=rcs, wall_s=time.perf_counter() - t0)
    crashes = [b for b in bad if isinstance(b["returncode"], int) and b["returncode"] < 0]
    em.record("cache_stress_summary", runs=rounds + (1 if args.smoke else 2) * conc, failures=len(bad),
              crashes=len(crashes), details=bad)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
