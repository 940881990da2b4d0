"""epipose_core.strict_json: non-finite numbers become null and are counted, never NaN."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from epipose_core import strict_json


def test_finite_documents_are_plain_json_without_the_count():
    document = {"a": 1.5, "b": [1, 2, 3], "c": {"d": "text", "e": None, "f": True}}
    text = strict_json.dumps(document)
    assert strict_json.loads(text) == document
    assert json.loads(text) == document


def test_nan_and_infinity_become_null_with_their_count_and_paths():
    document = {
        "loss": float("nan"),
        "values": [1.0, float("inf"), -float("inf")],
        "nested": {"array": np.array([[0.0, np.nan]]), "scalar": np.float32("nan")},
    }
    parsed = strict_json.loads(strict_json.dumps(document))
    assert parsed["loss"] is None
    assert parsed["values"] == [1.0, None, None]
    assert parsed["nested"] == {"array": [[0.0, None]], "scalar": None}
    assert parsed["nonfinite_count"] == 5
    assert parsed["nonfinite_paths"] == [
        "loss", "values[1]", "values[2]", "nested.array[0][1]", "nested.scalar",
    ]  # fmt: skip


def test_numpy_values_keys_and_paths_are_converted():
    document = {np.int64(3): np.int32(4), "path": Path("/tmp/x"), "pair": (np.bool_(True), 2)}
    assert strict_json.loads(strict_json.dumps(document)) == {
        "3": 4, "path": "/tmp/x", "pair": [True, 2]
    }  # fmt: skip


def test_the_paths_listed_are_capped_but_the_count_is_not():
    parsed = strict_json.loads(strict_json.dumps({"x": [math.nan] * 200}))
    assert parsed["nonfinite_count"] == 200
    assert len(parsed["nonfinite_paths"]) == strict_json.MAX_PATHS


@pytest.mark.parametrize("text", ['{"a": NaN}', "[Infinity]", '{"a": -Infinity}'])
def test_the_strict_reader_refuses_what_python_json_accepts(text):
    json.loads(text)  # Python's own reader takes it
    with pytest.raises(ValueError, match="not JSON"):
        strict_json.loads(text)


def test_non_finite_outside_an_object_and_key_clashes_are_refused():
    with pytest.raises(ValueError, match="only an object"):
        strict_json.dumps([float("nan")])
    with pytest.raises(ValueError, match="already holds"):
        strict_json.dumps({"nonfinite_count": 1, "x": float("nan")})
    with pytest.raises(TypeError, match=r"x\[0\]: 'object' is not JSON"):
        strict_json.dumps({"x": [object()]})
