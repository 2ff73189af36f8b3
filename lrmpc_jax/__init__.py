"""lrmpc_jax: JAX-accelerated, differentiable linearized min-max robust MPC.

Importing the package enables JAX's float64 mode (``jax_enable_x64``): this is
the one place the library changes a global JAX setting, because every solver
here (the hard-case LRMPC QP in particular) needs float64.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import _results as RESULTS  # noqa: E402
from .model import DROOP as DROOP, Model as Model, droop_rhs as droop_rhs  # noqa: E402
from .problem import (  # noqa: E402
    Problem as Problem,
    make_problem as make_problem,
    paper_problem as paper_problem,
    theta_mirror as theta_mirror,
    theta_real as theta_real,
)
from .integrate import predict as predict, rk4_step as rk4_step, step_sample as step_sample  # noqa: E402
from .sensitivity import linearize as linearize  # noqa: E402
from .qp import QPSolution as QPSolution, solve_box_qp as solve_box_qp  # noqa: E402

__version__ = "0.1.0"
from .controllers.nmpc import NMPC as NMPC, NMPCSolution as NMPCSolution  # noqa: E402
from .simulate import Trajectory as Trajectory, day_night_light as day_night_light, simulate as simulate  # noqa: E402
from .linesearch import GoldenResult as GoldenResult, golden_section as golden_section  # noqa: E402
from .references import (  # noqa: E402
    CASE1_D_REF as CASE1_D_REF,
    case1_references as case1_references,
    case2_references as case2_references,
    equilibrium as equilibrium,
)
from .rrls import RRLSSolution as RRLSSolution, rrls as rrls, rrls_lower_level as rrls_lower_level  # noqa: E402
from .controllers.lrmpc import LRMPC as LRMPC, LRMPCSolution as LRMPCSolution  # noqa: E402
from .montecarlo import (  # noqa: E402
    MonteCarloResult as MonteCarloResult,
    draw_parameters as draw_parameters,
    monte_carlo as monte_carlo,
    summarize as summarize,
)
from .tuning import TuneResult as TuneResult, closed_loop_objective as closed_loop_objective, tune as tune  # noqa: E402
from .controllers.rnmpc import RNMPC as RNMPC, RNMPCSolution as RNMPCSolution  # noqa: E402
from .estimate import EKF as EKF, EKFState as EKFState  # noqa: E402
