"""Command line: ``lrmpc reproduce | montecarlo | tune | bench``."""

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
    ax[0].legend(); ax[0].set_ylabel("X")
    ax[1].step(traj.t[:-1], traj.u, where="post"); ax[1].set_ylabel("D [1/d]"); ax[1].set_xlabel("t [d]")
    path = os.path.join(args.out, "demo_nmpc.png")
    fig.savefig(path, dpi=120)
    print(f"mean |X - X_ref| = {float(np.mean(np.abs(traj.error))):.4f}; wrote {path}")


def _cmd_reproduce(args):
    from .reproduce import reproduce

    s = reproduce(out=args.out, runs=args.runs, quick=args.quick, seed=args.seed, progress=not args.no_progress)
    with open(f"{args.out}/report.md") as f:
        print(f.read())
    print(f"wrote figures, tables and summary.json to {args.out} in {s['total_wall_time_s']:.1f} s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lrmpc", description="lrmpc_jax: linearized min-max robust MPC in JAX")
    sub = p.add_subparsers(dest="cmd")
    d = sub.add_parser("demo", help="one NMPC closed loop on the paper's problem, with its plot")
    d.add_argument("--out", default="results", help="output folder (default ./results)")
    d.set_defaults(func=_cmd_demo)
    r = sub.add_parser("reproduce", help="the paper's study (SPEC section 5): figures 1-7, tables III-IV, summary.json")
    r.add_argument("--out", default="results", help="output folder (default ./results)")
    r.add_argument("--runs", type=int, default=100, help="Monte-Carlo runs (default 100)")
    r.add_argument("--quick", action="store_true", help="10 runs, fewer timing samples: well under a minute")
    r.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_reproduce)
    return p


def main(argv=None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if not getattr(args, "cmd", None):
        p.print_help()
        return 0
    args.func(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
