"""drifteval: Monte Carlo evaluation of drift-capable MPC and ESC in winter driving scenarios.

Importing the package configures JAX once (float64, persistent compilation cache), before any
model is traced. See :mod:`drifteval._jax`.
"""

from drifteval._jax import configure_jax

__version__ = "0.1.0"

configure_jax()
