"""Controllers that tell which car they were given, for tests/test_beliefs.py (workers import
this module by its dotted name, as tests/fault_plugins.py)."""

from __future__ import annotations

import numpy as np

from drifteval.control.base import Command
from drifteval.control.esc import make_esc

TOLD = ("m", "C_r", "a", "b")


class Teller:
    """The ESC, reporting the car its factory and its ``init`` were given (``told_*``)."""

    namespace = "told"

    def __init__(self, inner, factory_car) -> None:
        self.inner, self.name = inner, "teller"
        self.factory_car = factory_car

    def init(self, scenario):
        self.init_car = scenario.vehicle
        return self.inner.init(scenario)

    def step(self, state, meas):
        return self.inner.step(state, meas)

    def summary(self, state):
        out = {f"factory_{k}": float(getattr(self.factory_car, k)) for k in TOLD}
        out.update({f"init_{k}": float(getattr(self.init_car, k)) for k in TOLD})
        return out


def make_teller(scenario=None, **options):
    return Teller(make_esc(scenario, **options), scenario.vehicle)


class Constant:
    """A fixed steering angle and drive torque, whatever the car (open loop)."""

    name = "constant"
    namespace = "constant"

    def __init__(self, delta: float, torque: float) -> None:
        self.u = np.array([delta, torque, 0.0, 0.0, 0.0, 0.0])

    def init(self, scenario):
        return None

    def step(self, state, meas):
        return Command(u_start=self.u, u_end=self.u), state, {}

    def summary(self, state):
        return {}


def make_constant(scenario=None, delta: float = 0.01, torque: float = 300.0):
    return Constant(delta, torque)
