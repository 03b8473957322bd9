"""pipeline.geometry.fit: the Deep3DBox translation, exact on exact inputs."""

from __future__ import annotations

import numpy as np
import pytest

from monobev_data.pipeline.geometry.boxes import box_corners, projected_extent
from monobev_data.pipeline.geometry.fit import fit_translation

# KITTI 000000's P2
P2 = np.array([[721.5377, 0.0, 609.5593, 44.85728], [0.0, 721.5377, 172.854, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])


@pytest.mark.parametrize("loc, hwl, ry", [((2.5, 1.6, 15.0), (1.5, 1.6, 3.9), 0.7), ((-8.0, 1.7, 32.0), (1.6, 1.7, 4.2), -2.1),
                                          ((0.3, 1.5, 6.0), (1.9, 0.6, 0.8), 3.0), ((14.0, 2.0, 55.0), (3.2, 2.5, 9.0), 1.57)])
def test_exact_inputs_give_the_location_back(loc, hwl, ry):
    box = projected_extent(P2, box_corners(loc, hwl, ry))
    got, err = fit_translation(box, hwl, ry, P2)
    assert err < 1e-6 and np.allclose(got, loc, atol=1e-6), (got, err)


def test_random_exact_cases_and_a_noisy_one():
    rng = np.random.default_rng(0)
    for _ in range(20):
        loc = (rng.uniform(-15, 15), rng.uniform(1, 2.5), rng.uniform(5, 70))
        hwl, ry = (rng.uniform(1.3, 2.0), rng.uniform(1.5, 2.0), rng.uniform(3.5, 5.0)), rng.uniform(-np.pi, np.pi)
        box = projected_extent(P2, box_corners(loc, hwl, ry))
        got, err = fit_translation(box, hwl, ry, P2)
        assert err < 1e-5 and np.allclose(got, loc, atol=1e-5)
    got, err = fit_translation(box + [1.0, -1.0, 0.5, 0.5], hwl, ry, P2)  # a few px off: close, not exact
    assert err > 0 and abs(got[2] - loc[2]) < 0.05 * loc[2]


def test_an_empty_box_is_refused():
    with pytest.raises(ValueError, match="is empty"):
        fit_translation([10, 10, 10, 20], (1.5, 1.6, 3.9), 0.0, P2)
