"""gcs.control.geometry against brute force on random points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gcs.control.geometry import close_pairs, nearest_distance


@settings(max_examples=60, deadline=None)
@given(n=st.integers(0, 60), seed=st.integers(0, 2**31 - 1), spread=st.floats(0.1, 100.0))
def test_nearest_distance_and_close_pairs_match_the_full_distance_matrix(n, seed, spread):
    points = np.random.default_rng(seed).normal(size=(n, 2)) * spread
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    off = d[~np.eye(n, dtype=bool)]
    assert nearest_distance(points) == (pytest.approx(off.min(), rel=1e-12) if n > 1 else np.inf)
    radius = spread
    brute = {(i, j) for i in range(n) for j in range(i + 1, n) if d[i, j] <= radius}
    assert {tuple(p) for p in close_pairs(points, radius)} == brute
