"""Co-simulation scenarios: the shipped scenario files (``*.toml`` here and in ``faults/``) and the
code that reads them.

- :mod:`.schema`: the scenario file format, validated into a frozen ``Scenario``; ``--set`` and
  the other overrides;
- :mod:`.fmu_files`: the checks of an FMU archive before anything unpacks it, and its model
  description;
- :mod:`.binding`: a scenario bound to its FMUs' model descriptions, the ``Plan`` the engines run;
- :mod:`.ordering`: the Gauss-Seidel stepping order.

Imports go one way: binding -> ordering, fmu_files -> schema. The engines (``cosim.engine``)
import the plan's types from here; nothing here imports an engine or a study.
"""
