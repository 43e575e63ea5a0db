"""The formation maths agree with the independent test vectors of /work/shared/vectors (SPEC §1-3)."""

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_formation.formation import direct, inverse, jacobian, wrap_angle

_CANDIDATES = [
    Path(__file__).resolve().parents[1] / "tests" / "data" / "formation.json",
    Path("/work/shared/vectors/formation.json"),
]
_PATH = next((p for p in _CANDIDATES if p.exists()), None)
CASES = json.loads(_PATH.read_text())["cases"] if _PATH else []
pytestmark = pytest.mark.skipif(not CASES, reason="formation.json test vectors not found")


def _qdiff(a, b):
    d = np.asarray(a) - np.asarray(b)
    d[6:9] = wrap_angle(d[6:9])
    return d


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"x0={c['x'][0]:.3f}")
def test_direct_map_matches_vectors(case):
    assert np.abs(_qdiff(direct(case["x"]), case["q"])).max() < 1e-10


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"x0={c['x'][0]:.3f}")
def test_inverse_map_matches_vectors(case):
    assert np.abs(inverse(case["q"]) - np.asarray(case["x"])).max() < 1e-10


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"x0={c['x'][0]:.3f}")
def test_jacobian_matches_vectors(case):
    assert np.abs(jacobian(case["x"]) - np.asarray(case["J"])).max() < 1e-10
