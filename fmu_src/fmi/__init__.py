"""The FMI layer of the project's FMUs (pythonfmu 0.7.0 co-simulation slaves): the slave base and
its lifecycle (:mod:`.slave`), the serialised FMU state (:mod:`.state_codec`), the
modelDescription post-processing (:mod:`.model_description`), the units (:mod:`.units`) and the
sample clock of the sampled controllers (:mod:`.sampling`). It imports the numerical core
nowhere; the FMUs (``fmu_src/*_fmu.py``, ``plant_model/*_fmu.py``) build on it.
"""
