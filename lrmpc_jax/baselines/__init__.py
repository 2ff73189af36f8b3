"""Reference implementations outside JAX, for timing and agreement checks.

:mod:`lrmpc_jax.baselines.scipy_baseline` holds NMPC, RNMPC and LRMPC written
the way a careful numpy/scipy user would write them (numpy RK4, finite-difference
Jacobians, ``scipy.optimize``). It imports no JAX and shares no code with the
rest of the package, so comparing the two compares equal work done two ways.
"""

from .scipy_baseline import (  # noqa: F401
    BaselineSolution as BaselineSolution,
    ProblemData as ProblemData,
    RRLSResult as RRLSResult,
    ScipyLRMPC as ScipyLRMPC,
    ScipyNMPC as ScipyNMPC,
    ScipyRNMPC as ScipyRNMPC,
    ScipyTrajectory as ScipyTrajectory,
    fd_linearize as fd_linearize,
    predict_states as predict_states,
    problem_data as problem_data,
    rrls_scipy as rrls_scipy,
    simulate_scipy as simulate_scipy,
)
