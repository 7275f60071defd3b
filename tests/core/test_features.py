"""Motion features on a moving synthetic square: the two-channel difference and Farneback flow
point the way the square moves (in the geometry's pixel axes)."""

import numpy as np
import pytest

from ogm_infer.features import (FarnebackParams, farneback_flow, motion_features,
                                two_channel_difference, zero_features)


def square(row: int, col: int, size: int = 64, side: int = 8) -> np.ndarray:
    g = np.zeros((size, size), np.float32)
    g[row:row + side, col:col + side] = 1.0
    return g


def test_two_channel_difference_splits_appearing_and_vanishing_cells():
    prev, curr = square(20, 20), square(20, 23)    # moved 3 columns right
    f = two_channel_difference(prev, curr)
    assert f.shape == (2, 64, 64) and f.dtype == np.float32
    appear, vanish = f
    assert appear.min() >= 0 and vanish.min() >= 0
    assert np.array_equal(appear > 0, (curr > 0) & (prev == 0))    # leading edge: cols 28..30
    assert np.array_equal(vanish > 0, (prev > 0) & (curr == 0))    # trailing edge: cols 20..22
    assert appear[20:28, 28:31].all()
    assert vanish[20:28, 20:23].all()
    # probabilities (fed-back predictions) work the same way
    f = two_channel_difference(np.full((4, 4), 0.75, np.float32), np.full((4, 4), 0.25, np.float32))
    assert np.allclose(f[0], 0.0) and np.allclose(f[1], 0.5)


@pytest.mark.parametrize("drow, dcol", [(0, 2), (0, -2), (2, 0), (-2, 0)])
def test_farneback_flow_points_along_the_motion(drow, dcol):
    prev, curr = square(28, 28, side=10), square(28 + drow, 28 + dcol, side=10)
    flow = farneback_flow(prev, curr)
    assert flow.shape == (2, 64, 64) and flow.dtype == np.float32
    inside = curr > 0
    du, dv = flow[0][inside].mean(), flow[1][inside].mean()
    # channel 0 along columns (+u), channel 1 along rows (+v): the square's displacement
    assert np.sign(round(du, 1)) == np.sign(dcol) and np.sign(round(dv, 1)) == np.sign(drow)
    assert abs(du - dcol) < 1.0 and abs(dv - drow) < 1.0


def test_first_step_and_kinds():
    g = square(10, 10)
    assert motion_features("none", None, g) is None
    assert np.array_equal(motion_features("diff", None, g), zero_features(g.shape))
    assert np.array_equal(motion_features("farneback", g, g, FarnebackParams()),
                          farneback_flow(g, g))
    with pytest.raises(ValueError, match="unknown motion feature"):
        motion_features("optical", g, g)
    with pytest.raises(ValueError, match="one shape"):
        two_channel_difference(g, g[:-1])


def test_farneback_params_round_trip():
    p = FarnebackParams(winsize=9, levels=2)
    assert FarnebackParams.from_dict(p.to_dict()) == p
