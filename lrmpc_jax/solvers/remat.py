"""What reverse mode stores of a solve instead of running it again (``jax.checkpoint`` names).

The closed loop (:func:`lrmpc_jax.simulate.simulate_core`) rematerialises each sample in
reverse mode (``jax.checkpoint`` of the sample's body): the gradient's memory stays
O(steps x state) instead of holding every intermediate of every solver. Recomputing a
sample would, by default, run its solver's iterative searches again (the SQP iterations of
the NMPC, the active-set loops of the QPs, the LRMPC's lambda search). Those searches run on
``stop_gradient`` copies: their results (iterates, active sets, the located lambda) enter the
derivatives only as constants of the final, differentiable solve on the found active set
(the implicit function theorem, :mod:`lrmpc_jax.solvers.implicit`). So the solvers mark
those results with :func:`keep`, and the closed loop checkpoints with :data:`POLICY`, which
stores exactly the marked values (a few vectors per sample) and recomputes everything else:
the backward pass no longer repeats the searches (less to compile, less to run; the values
and their derivatives are the same up to rounding).

Marked: the NMPC's SQP result (:class:`~lrmpc_jax.controllers.nmpc.NMPC`), the box QP's
active-set loop (:func:`~lrmpc_jax.solvers.qp.solve_box_qp_core`: every LRMPC lower-level
solve without state rows) and the LRMPC's lambda search (:func:`~lrmpc_jax.solvers.rrls.rrls_core`).
Not marked: the search of the QP with inequality rows
(:func:`~lrmpc_jax.solvers.ineq_qp.solve_qp_core`, the constrained LRMPC's lower level): its
result holds three n x n factorisations, which stored per sample would multiply the
gradient's memory (the CSTR's LRMPC objective, 8 runs x 50 samples: 21 -> 132 MB); it is
recomputed as before. (The constrained NMPC's QPs sit inside its SQP loop, whose result is kept.)

Outside a ``jax.checkpoint`` with this policy (a plain solve, a forward simulation, a
Monte-Carlo batch) :func:`keep` is the identity: it adds nothing to the compiled program.
"""

from __future__ import annotations

import jax
from jax.ad_checkpoint import checkpoint_name

__all__ = ["NAME", "POLICY", "keep"]

#: the ``checkpoint_name`` of the values :func:`keep` marks
NAME = "lrmpc_search_result"

#: ``jax.checkpoint`` policy: store the marked search results, recompute the rest
POLICY = jax.checkpoint_policies.save_only_these_names(NAME)


def keep(tree):
    """Mark every array of ``tree`` (a search's result, computed without derivatives) as stored
    for reverse mode under :data:`POLICY`; the identity otherwise."""
    return jax.tree_util.tree_map(lambda a: checkpoint_name(a, NAME), tree)
