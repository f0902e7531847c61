"""`draw_subsets` and `build_scene`."""

import numpy as np
import pytest

from fluorotwin.evaluate import draw_subsets


def test_draw_subsets_counts_uniqueness_and_determinism():
    subsets = draw_subsets(12, total=200, n_range=(2, 5), seed=3)
    flat = [s for per in subsets for s in per]
    assert len(flat) == 200
    assert all(s[0] == i for i, per in enumerate(subsets) for s in per)
    assert all(len(set(s)) == len(s) for s in flat)
    for per in subsets:
        assert len({frozenset(s) for s in per}) == len(per)
    sizes = np.bincount([len(s) for s in flat])
    assert sizes[2:6].min() >= 48 and sizes[2:6].max() <= 52
    assert draw_subsets(12, total=200, seed=3) == subsets
    with pytest.raises(ValueError, match="n_range"):
        draw_subsets(3, n_range=(2, 5))
