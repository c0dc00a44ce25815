"""Benchmark floor with the controller's traffic: the pass-through controller (u = -y) with as many
further outputs as paper-100s records from the controller (Real ``r[1..30]``, Integer ``i[1..2]``,
each a copy of the input), so that the floor reads and records the same number of values."""
from pythonfmu import Fmi2Causality, Fmi2Slave, Integer, Real

N_REAL, N_INT = 30, 2


class WideEchoController(Fmi2Slave):
    """u = -y, and copies of y on every other output."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.y = 0.0
        self.u = 0.0
        self.r = [0.0] * N_REAL
        self.i = [0] * N_INT
        self.register_variable(Real("y", causality=Fmi2Causality.input))
        self.register_variable(Real("u", causality=Fmi2Causality.output))
        for j in range(N_REAL):
            self.register_variable(Real(f"r[{j + 1}]", causality=Fmi2Causality.output,
                                        getter=lambda j=j: self.r[j]))
        for j in range(N_INT):
            self.register_variable(Integer(f"i[{j + 1}]", causality=Fmi2Causality.output,
                                           getter=lambda j=j: self.i[j]))

    def do_step(self, current_time, step_size):
        self.u = -self.y
        self.r = [self.y] * N_REAL
        return True
