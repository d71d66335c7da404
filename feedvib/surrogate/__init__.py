"""Surrogate dynamics models identified from recordings (``feedvib fit``).

The grey-box model is the plant structure of docs/design.md §3 with parameters estimated by
nonlinear least squares, started from a frequency-domain estimate; every parameter carries a
95 % confidence interval. :func:`feedvib.surrogate.model.load_surrogate` reads the model file
and ``.to_rig_config()`` turns it into a rig the simulator and the env run on.
"""

from feedvib.surrogate.model import Estimate, SensorEstimate, Surrogate, load_surrogate

__all__ = ["Estimate", "SensorEstimate", "Surrogate", "load_surrogate"]
