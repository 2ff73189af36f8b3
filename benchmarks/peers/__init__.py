"""Peer benchmark: the same closed loops with CasADi + IPOPT and do-mpc (``python benchmarks/peers/run_peers.py``).

Only this benchmark imports ``casadi`` / ``do_mpc`` (the ``peers`` extra); the library ``lrmpc_jax`` never does.
"""
