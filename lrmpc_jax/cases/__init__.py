"""Case studies: concrete models and problems built on the generic library.

:mod:`lrmpc_jax.cases.droop` is the paper's Droop photobioreactor (its model,
Tables I-II, the extreme plants, the reference generators, the light profile
and a numpy/scipy baseline of the three controllers).
"""
