"""Drift-capable nonlinear MPC (paper section III): SQP over OSQP with JAX derivatives."""

from drifteval.control.mpc.controller import MPCController, make_mpc
from drifteval.control.mpc.params import MPCParams

__all__ = ["MPCController", "MPCParams", "make_mpc"]
