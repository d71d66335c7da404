"""The axis over ADS: the ``AxisIO`` interface, its pyads client and simulated rig, the safety
envelope and the fixed-rate control loop.

Names are imported lazily so that importing one module of the package stays light and pyads
loads only with :class:`PyadsAxis`. The symbols the PLC serves (the ADS contract) are in
:mod:`feedvib.plc.symbols`, below this package and the virtual PLC alike.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "AxisIO": "feedvib.ads.axis_io",
    "AxisState": "feedvib.ads.axis_io",
    "PyadsAxis": "feedvib.ads.axis",
    "SimAxis": "feedvib.ads.sim_axis",
    "SafeAxis": "feedvib.ads.safety",
    "ControlLoop": "feedvib.ads.loop",
    "LoopStats": "feedvib.ads.loop",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'feedvib.ads' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
