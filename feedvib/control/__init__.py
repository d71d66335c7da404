"""Model-based moves: input shapers, shaped and unshaped moves, the time-optimal move, and
all of them as SB3-style policies (:mod:`feedvib.control.policies`)."""

from feedvib.control.shapers import SHAPER_TYPES, Shaper, design_shaper, residual_vibration_ratio

__all__ = ["SHAPER_TYPES", "Shaper", "design_shaper", "residual_vibration_ratio"]
