"""lrmpc_jax.bench helpers that change how timings are taken (pinning)."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import pytest

from lrmpc_jax import bench

PIN_SCRIPT = textwrap.dedent(
    """
    import json, os
    from lrmpc_jax import bench
    bench.pin_to_core(min(os.sched_getaffinity(0)))
    import jax.numpy as jnp, lrmpc_jax as lj
    prob = lj.paper_problem()
    sol = lj.LRMPC(prob).solve(prob.x0, jnp.full(5, 0.71), jnp.full(5, 25.0))
    print(json.dumps({"affinity": sorted(os.sched_getaffinity(0)), "converged": bool(sol.converged),
                      "machine_affinity": bench.machine_info()["affinity"]}))
    """
)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_pin_to_core_in_a_fresh_process():
    first = min(os.sched_getaffinity(0))
    out = subprocess.run([sys.executable, "-c", PIN_SCRIPT], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    assert rec["affinity"] == [first] and rec["machine_affinity"] == [first]
    assert rec["converged"]


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is Linux-only")
def test_pin_to_core_refuses_after_jax_started():
    jax.devices()  # the test session's backend is running
    before = os.sched_getaffinity(0)
    with pytest.raises(RuntimeError, match="before JAX"):
        bench.pin_to_core(min(before))
    assert os.sched_getaffinity(0) == before
