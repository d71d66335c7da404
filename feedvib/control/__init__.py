"""Model-based moves: input shapers, shaped and unshaped moves, the time-optimal move, and
all of them as SB3-style policies (:mod:`feedvib.control.policies`)."""

from feedvib.control.shapers import (
    SHAPER_DEFS,
    SHAPER_TYPES,
    Shaper,
    design_shaper,
    residual_vibration_ratio,
    si_shaper,
)

__all__ = ["SHAPER_DEFS", "SHAPER_TYPES", "Shaper", "design_shaper", "residual_vibration_ratio",
           "si_shaper"]
