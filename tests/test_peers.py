"""Smoke test of the peer benchmark (benchmarks/peers): CasADi + IPOPT and do-mpc against lrmpc_jax.

Skips when the ``peers`` extra (do-mpc, CasADi) is not installed. Tiny sizes: the Droop NMPC's open-loop agreement
with the CasADi RK4 NMPC at 2 states, 3-sample closed loops of the peers on the library's plant map, and the
report writer.
"""

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("casadi", reason="the peers extra is not installed (pip install -e '.[peers]')")
pytest.importorskip("do_mpc", reason="the peers extra is not installed (pip install -e '.[peers]')")

PEERS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "peers")
sys.path.insert(0, PEERS)

import run_peers
from casadi_nmpc import CasadiMPC
from dompc_peer import DompcDroop

import lrmpc_jax as lj

STEPS = 3


@pytest.fixture(scope="module")
def droop():
    prob = lj.paper_problem()
    x0, U, Y, theta = run_peers.droop_loops(prob, STEPS)["scenario 1 (theta_real plant)"]
    ctrl = lj.NMPC(prob)
    ours = run_peers.ours_loop(ctrl, prob, x0, U, Y, STEPS, theta)
    return prob, ctrl, ours, (x0, U, Y, theta)


def test_library_does_not_import_the_peers():
    code = "import sys, lrmpc_jax; assert 'casadi' not in sys.modules and 'do_mpc' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_droop_nmpc_open_loop_agreement(droop):
    prob, ctrl, ours, (x0, U, Y, theta) = droop
    judge = CasadiMPC(prob, tol=1e-10, ipopt={"ipopt.bound_relax_factor": 0.0})
    rows = run_peers.agreement("Droop", prob, ctrl, [("CasADi+IPOPT", judge)], ours, U, Y, [1, 2], judge, "1e-10",
                               lambda r: None)
    (row,) = rows
    assert row["failed"] == 0
    assert row["max_abs_du"] <= 1e-5
    assert row["max_rel_cost_diff"] <= 1e-7
    assert row["cost_definition_rel_diff"] <= 1e-12  # the CasADi cost is the library's cost


def test_peer_closed_loops_on_the_same_plant(droop, tmp_path):
    prob, ctrl, ours, (x0, U, Y, theta) = droop
    plant = run_peers.make_plant(prob)
    u0 = np.clip(U[0], prob.u_min, prob.u_max)
    rows = [dict(name="peers_closed_loop", problem="Droop", loop="smoke", controller="NMPC", tool="lrmpc_jax",
                 formulation="ours", steps=STEPS, setup_s=0.0, **run_peers.metrics(prob, ours, Y, STEPS))]
    for tool, peer, atol in (("CasADi+IPOPT", CasadiMPC(prob), 1e-6),
                             ("do-mpc (collocation)", DompcDroop(prob, "collocation"), 1e-4)):
        res = run_peers.peer_loop(peer, prob, plant, x0, U, Y, STEPS, theta, u0)
        assert res["failed"] == 0
        np.testing.assert_allclose(res["u"], ours["u"], atol=atol)  # collocation: a different discretisation
        m = run_peers.metrics(prob, res, Y, STEPS)
        assert np.isfinite(m["median_ms"]) and m["mean_abs_error"] >= 0
        rows.append(dict(name="peers_closed_loop", problem="Droop", loop="smoke", controller="NMPC", tool=tool,
                         formulation="peer", steps=STEPS, setup_s=0.0, **m))
    info = {"platform": "test", "cpu_count": 1, "jax_backend": "cpu", "do_mpc": "-", "casadi": "-", "ipopt": "-",
            "jax": "-", "loadavg_start": [], "loadavg_end": []}

    class Args:
        smoke = True

    run_peers.write_report(str(tmp_path), rows, [], [], info, Args(), 0.0)
    for f in ("peers.md", "peers.json", "peers.png"):
        assert (tmp_path / f).stat().st_size > 0
