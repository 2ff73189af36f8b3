"""lrmpc_jax: JAX-accelerated, differentiable linearized min-max robust MPC.

Importing the package enables JAX's float64 mode (``jax_enable_x64``): this is
the one place the library changes a global JAX setting, because every solver
here (the hard-case LRMPC QP in particular) needs float64.

Layout: the generic library (``model``, ``problem``, ``integrate``,
``sensitivity``, ``solvers``, ``controllers``, ``simulate``, ``montecarlo``,
``batch``, ``estimate``, ``tuning``), the paper's case study (``cases.droop``) and the
application layer (``app``: the ``lrmpc`` command line, the reproduction, the
benchmark suite).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

__version__ = "0.2.0"

from . import _results as RESULTS
from . import compile_options, distributed, program_store, study
from .batch import simulate_batch
from .cases.droop import (
    CASE1_D_REF,
    DROOP,
    DayNightLight,
    case1_references,
    case2_references,
    day_night_light,
    droop_rhs,
    equilibrium,
    paper_problem,
    theta_mirror,
    theta_real,
)
from .controllers.base import Controller
from .controllers.lrmpc import LRMPC, LRMPCSolution
from .controllers.nmpc import NMPC, NMPCSolution
from .controllers.rnmpc import RNMPC, RNMPCSolution
from .estimate import EKF, EKFState
from .faults import ActuatorFaults, FaultFlags, MeasurementFaults
from .integrate import predict, rk4_step, step_sample
from .model import Model
from .montecarlo import MonteCarloResult, draw_parameters, monte_carlo, noise_keys, summarize
from .problem import Problem, growth_extremes, make_problem
from .sensitivity import linearize
from .simulate import PLANT_MESSAGES, Trajectory, simulate
from .solvers.linesearch import GoldenResult, golden_section
from .solvers.qp import QPSolution, solve_box_qp
from .solvers.rrls import RRLSSolution, rrls, rrls_lower_level
from .tuning import TuneResult, closed_loop_objective, tune

__all__ = [
    "ActuatorFaults", "FaultFlags", "MeasurementFaults", "PLANT_MESSAGES", "compile_options", "distributed",
    "program_store", "study",
    "CASE1_D_REF", "DROOP", "EKF", "EKFState", "GoldenResult", "LRMPC", "LRMPCSolution", "Model",
    "MonteCarloResult", "NMPC", "NMPCSolution", "Controller", "Problem", "QPSolution", "RESULTS", "RNMPC",
    "RNMPCSolution", "RRLSSolution", "TuneResult", "Trajectory", "case1_references", "case2_references",
    "closed_loop_objective", "DayNightLight", "day_night_light", "draw_parameters", "droop_rhs", "equilibrium",
    "golden_section", "growth_extremes", "linearize", "make_problem", "monte_carlo", "noise_keys", "paper_problem",
    "predict", "rk4_step", "rrls", "rrls_lower_level", "simulate", "simulate_batch", "solve_box_qp", "step_sample",
    "summarize", "theta_mirror", "theta_real", "tune",
]
