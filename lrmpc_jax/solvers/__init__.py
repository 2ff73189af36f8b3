"""Numerical solvers: box QP, minimax QP, SQP driver, line searches, robust regularised least squares."""
