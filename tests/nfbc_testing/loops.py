"""The stand-in loop (a gain controller on an integrator plant) as scenario TOML text, with
``{integrator}``-style placeholders for the stand-in FMUs' paths (fixture ``write_scenario``)."""
from __future__ import annotations

import textwrap

LOOP = """
    description = "stand-in loop: gain controller and integrator plant"
    start_time = {t0}
    stop_time = {t1}
    step = {h}
    connections = [
      {{ from = "plant.y", to = "controller.y" }},
      {{ from = "controller.u", to = "plant.u" }},
    ]

    [fmus.plant]
    path = "{{integrator}}"
    [fmus.controller]
    path = "{{gain}}"

    [start.plant]
    x0 = 0.2
    [start.controller]
    K = {K}
    r = 1.0

    [record]
    variables = ["plant.y", "controller.u", "plant.u", "controller.y", "plant.t_last"]
    columns = {{ "controller.y" = "y_meas", "plant.u" = "u_in" }}

    [metrics]
    y = "y"
    y_d = "y_meas"
    u = "u"
"""


def loop_text(t0: float = 0.0, t1: float = 1.0, h: float = 0.01, K: float = 3.0,
              extra: str = "") -> str:
    return LOOP.format(t0=t0, t1=t1, h=h, K=K) + textwrap.dedent(extra)
