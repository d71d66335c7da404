"""``import feedvib`` registers the env without loading gymnasium or torch (fresh interpreters)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _run(code: str) -> str:
    """Run ``code`` in a fresh interpreter that imports this checkout's feedvib."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, cwd=REPO, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_import_feedvib_loads_neither_gymnasium_nor_torch() -> None:
    out = _run("import sys, feedvib; print(feedvib.__file__, sorted("
               "m for m in ('gymnasium', 'torch', 'stable_baselines3', 'numpy') "
               "if m in sys.modules))")
    path, loaded = out.split(" ", 1)
    assert Path(path).parent == REPO / "feedvib"
    assert loaded == "[]"


@pytest.mark.parametrize("imports", [
    "import feedvib; import gymnasium as gym",
    "import gymnasium as gym; import feedvib",
    # Looking gymnasium up without importing it must not use the registration up.
    "import feedvib, importlib.util; importlib.util.find_spec('gymnasium'); "
    "import gymnasium as gym",
])
def test_make_works_after_plain_import_feedvib(imports: str) -> None:
    out = _run(f"{imports}\n"
               "env = gym.make('feedvib/FeedDrive-v0')\n"
               "obs, info = env.reset(seed=0)\n"
               "import sys\n"
               "print(type(env.unwrapped).__module__, obs.shape, "
               "type(gym.__spec__.loader).__name__, "
               "all(type(f).__module__ != 'feedvib' for f in sys.meta_path))")
    # The loader check: the module gymnasium got is the one a plain import gives it.
    assert out == "feedvib.envs.feed_drive (9,) SourceFileLoader True"


def test_gymnasium_alone_does_not_know_the_env() -> None:
    """The registration above comes from ``import feedvib``, not from gymnasium's plugins."""
    out = _run("import gymnasium as gym; print('feedvib/FeedDrive-v0' in gym.registry)")
    assert out == "False"
