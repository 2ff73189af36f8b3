"""The paper's problem: Tables I-II on the Droop model, and its two extreme plants."""

from __future__ import annotations

import math

import numpy as np

from ...problem import Problem, growth_extremes, make_problem
from .model import DROOP, DROOP_THETA_NOM
from .references import case1_references

__all__ = ["TS_PAPER", "TD_PAPER", "S_IN_PAPER", "I_OPT_PAPER", "X0_PAPER", "paper_problem", "theta_real",
    "theta_mirror"]

#: Table II: sampling period 10 min and RK4 step 12 s, in days.
TS_PAPER = 1.0 / 144.0
TD_PAPER = 1.0 / 7200.0
S_IN_PAPER = 100.0
I_OPT_PAPER = math.sqrt(150.0 * 2000.0)  # sqrt(K_sI K_iI) = 547.72...
X0_PAPER = (24.95, 4.0, 0.05)


def paper_problem(**overrides) -> Problem:
    """The paper's Droop photobioreactor problem (Tables I-II).

    Np = 5, Ts = 10 min, Td = 12 s, V = W = I, D in [0, 1.6], theta_nom of
    Table I, +-30 % box (``dtheta_max = 0.3 theta_nom``), w = [S_in, I_opt] with
    I_opt = sqrt(K_sI K_iI) ~ 547.7, x0 = [24.95, 4, 0.05], default references
    the case-1 ramps (:func:`~lrmpc_jax.cases.droop.references.case1_references`). Any field can be
    overridden by keyword, e.g. ``paper_problem(Np=10, Ts=1/72)``.

    Examples:
        >>> import lrmpc_jax as lj
        >>> prob = lj.paper_problem()
        >>> prob.Np, prob.n_sub
        (5, 50)
    """
    Np = overrides.get("Np", 5)
    Np_ok = isinstance(Np, (int, np.integer)) and not isinstance(Np, bool) and Np >= 1
    theta_nom = np.asarray(overrides.get("theta_nom", DROOP_THETA_NOM), dtype=np.float64)
    base = dict(
        model=DROOP,
        Np=Np,
        Ts=TS_PAPER,
        Td=TD_PAPER,
        V=np.eye(Np) if Np_ok else None,
        W=np.eye(Np) if Np_ok else None,
        u_min=0.0,
        u_max=1.6,
        theta_nom=theta_nom,
        dtheta_max=0.3 * theta_nom,
        w=np.array([S_IN_PAPER, I_OPT_PAPER]),
        x0=np.array(X0_PAPER),
        references=case1_references,
    )
    unknown = set(overrides) - set(base)
    if unknown:
        raise ValueError(f"paper_problem() got unknown field(s) {sorted(unknown)}; known: {sorted(base)}")
    base.update(overrides)
    return make_problem(**base)


def theta_real(prob: Problem):
    """The paper's worst-case plant: every parameter at the bound that makes X grow fastest.

    For Droop: [rho_m+, K_s-, mu_bar+, K_Q-, K_sI-, K_iI+].
    """
    return growth_extremes(prob)[0]


def theta_mirror(prob: Problem):
    """The opposite growth extreme: [rho_m-, K_s+, mu_bar-, K_Q+, K_sI+, K_iI-]."""
    return growth_extremes(prob)[1]
