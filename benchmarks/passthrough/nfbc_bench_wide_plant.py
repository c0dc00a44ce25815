"""Benchmark floor with the plant's traffic: the pass-through plant (y = 0.5 u) with as many further
outputs as paper-100s records from the plant (Real ``r[1..30]``, each a copy of the input)."""
from pythonfmu import Fmi2Causality, Fmi2Slave, Real

N_REAL = 30


class WideEchoPlant(Fmi2Slave):
    """y = 0.5 u, and copies of u on every other output."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.u = 0.0
        self.y = 0.01
        self.r = [0.0] * N_REAL
        self.register_variable(Real("u", causality=Fmi2Causality.input))
        self.register_variable(Real("y", causality=Fmi2Causality.output))
        for j in range(N_REAL):
            self.register_variable(Real(f"r[{j + 1}]", causality=Fmi2Causality.output,
                                        getter=lambda j=j: self.r[j]))

    def do_step(self, current_time, step_size):
        self.y = 0.5 * self.u
        self.r = [self.u] * N_REAL
        return True
