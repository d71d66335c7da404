"""feedvib: vibration-free point-to-point moves of feed axes.

``import feedvib`` registers the Gymnasium environment ``feedvib/FeedDrive-v0``, so that
``gymnasium.make("feedvib/FeedDrive-v0")`` works without importing :mod:`feedvib.envs` first.
Registering needs only the entry-point string, and this module does not import gymnasium
itself (about 150 ms) when nothing else has: the registration then happens the moment
gymnasium is imported. The env's module (and with it torch) loads only in ``gymnasium.make``.
"""

from __future__ import annotations

import sys

__version__ = "0.1.0"

ENV_ID = "feedvib/FeedDrive-v0"
"""Gymnasium id of :class:`feedvib.envs.feed_drive.FeedDriveEnv`."""
ENV_ENTRY_POINT = "feedvib.envs.feed_drive:FeedDriveEnv"


def register_envs() -> None:
    """Register ``feedvib/FeedDrive-v0`` with Gymnasium (once; imports gymnasium)."""
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENV_ENTRY_POINT)


class _RegisterWhenGymnasiumLoads:
    """A meta path finder that runs :func:`register_envs` once ``import gymnasium`` is done.

    It finds nothing itself: it asks the other finders for gymnasium's spec and wraps its
    loader, so that the module gymnasium gets is the one it would have got anyway. It leaves
    ``sys.meta_path`` only when gymnasium has been executed (a mere ``find_spec`` lookup does
    not use it up). Plain classes, not ``importlib.abc``: importing that alone costs 9 ms.
    """

    def __init__(self) -> None:
        self._looking = False

    # (Annotations with builtins only: importing ``typing`` would triple this module's cost.)
    def find_spec(self, fullname: str, path: object = None, target: object = None) -> object:
        if fullname != "gymnasium" or self._looking:
            return None
        self._looking = True  # the finders asked below may ask the meta path again
        try:
            for finder in list(sys.meta_path):
                find_spec = None if finder is self else getattr(finder, "find_spec", None)
                spec = None if find_spec is None else find_spec(fullname, path, target)
                if spec is not None:
                    break
            else:
                return None
        finally:
            self._looking = False
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _RegisteringLoader(spec.loader, self)
        return spec


class _RegisteringLoader:
    def __init__(self, loader: object, finder: _RegisterWhenGymnasiumLoads) -> None:
        self._loader = loader
        self._finder = finder

    def create_module(self, spec: object) -> object:
        return self._loader.create_module(spec)

    def exec_module(self, module: object) -> None:
        # Hand the module its real loader before it runs, as if we had never been there.
        module.__loader__ = self._loader
        if module.__spec__ is not None:
            module.__spec__.loader = self._loader
        self._loader.exec_module(module)
        if self._finder in sys.meta_path:
            sys.meta_path.remove(self._finder)
        register_envs()


if "gymnasium" in sys.modules:
    register_envs()
elif not any(isinstance(f, _RegisterWhenGymnasiumLoads) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterWhenGymnasiumLoads())
