"""drifteval: Monte Carlo evaluation of drift-capable MPC and ESC in winter driving scenarios.

Importing the package imports no JAX: drifteval configures JAX (float64, the persistent
compilation cache) at its first use of it, before any model is traced
(:mod:`drifteval._jax`). Code of your own that computes with JAX before drifteval does calls
:func:`configure_jax` first.
"""

from drifteval._jax import configure_jax  # noqa: F401

__version__ = "0.1.0"
