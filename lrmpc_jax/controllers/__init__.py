"""The MPC controllers: NMPC (nominal), RNMPC (min-max over scenarios), LRMPC (linearized robust)."""
