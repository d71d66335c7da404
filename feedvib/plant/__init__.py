"""The simulated physics (docs/design.md §3), below every part that simulates: the plant's
parameters (:mod:`~feedvib.plant.params`), its linear model (:mod:`~feedvib.plant.model`), the
simulator that steps it over a batch of rigs (:mod:`~feedvib.plant.dynamics`) and what its
sensors report (:mod:`~feedvib.plant.sensors`).

The env, the surrogate fit, the model-based moves, the simulated axis and the virtual PLC all
run this code; it imports only the foundation (config, errors).
"""
