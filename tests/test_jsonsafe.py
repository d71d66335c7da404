"""The one JSON-safe conversion every JSON output goes through."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from feedvib.jsonsafe import to_jsonable


def test_numpy_paths_and_non_finite_values():
    value = {1: np.array([1.0, np.nan]), "p": Path("/tmp/x"), "t": (np.float32(0.5), np.inf),
             "n": np.int64(3), "b": np.bool_(True)}
    plain = to_jsonable(value)
    assert plain == {"1": [1.0, None], "p": "/tmp/x", "t": [0.5, None], "n": 3, "b": True}
    json.dumps(plain, allow_nan=False)


@given(st.recursive(st.one_of(st.floats(), st.integers(), st.text(), st.booleans(), st.none()),
                    lambda inner: st.lists(inner) | st.dictionaries(st.text(), inner),
                    max_leaves=20))
def test_any_nested_value_becomes_strict_json_and_finite_values_survive(value):
    text = json.dumps(to_jsonable(value), allow_nan=False)
    back = json.loads(text)

    def same(a, b):
        if isinstance(a, float) and not math.isfinite(a):
            return b is None
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        if isinstance(a, list):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
        return a == b

    assert same(value, back)
