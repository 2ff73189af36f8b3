"""The paper's case study: the Droop photobioreactor.

- :mod:`~lrmpc_jax.cases.droop.model`: the Droop ODE (:data:`DROOP`);
- :mod:`~lrmpc_jax.cases.droop.problem`: Tables I-II (:func:`paper_problem`),
  the extreme plants :func:`theta_real` / :func:`theta_mirror`;
- :mod:`~lrmpc_jax.cases.droop.references`: the equilibrium and the case-1 /
  case-2 references;
- :mod:`~lrmpc_jax.cases.droop.light`: the day/night light profile;
- :mod:`~lrmpc_jax.cases.droop.scipy_baseline`: NMPC, RNMPC and LRMPC written
  with numpy/scipy only (no JAX), for timing and agreement checks.
"""

from .light import DayNightLight as DayNightLight
from .light import day_night_light as day_night_light
from .model import DROOP as DROOP
from .model import DROOP_THETA_NAMES as DROOP_THETA_NAMES
from .model import DROOP_THETA_NOM as DROOP_THETA_NOM
from .model import droop_output as droop_output
from .model import droop_rhs as droop_rhs
from .problem import I_OPT_PAPER as I_OPT_PAPER
from .problem import TD_PAPER as TD_PAPER
from .problem import TS_PAPER as TS_PAPER
from .problem import paper_problem as paper_problem
from .problem import theta_mirror as theta_mirror
from .problem import theta_real as theta_real
from .references import CASE1_D_REF as CASE1_D_REF
from .references import References as References
from .references import case1_references as case1_references
from .references import case2_references as case2_references
from .references import equilibrium as equilibrium
