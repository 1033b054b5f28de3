"""The hand size option (maghand.forward.hand.HandModel.scaled) against the default hand: every joint and the
palm's markers ``scale`` times as far from the palm, the marker axes unchanged, side and mounting kept, and
scale 1 the default hand itself."""

from __future__ import annotations

import numpy as np
import pytest

from maghand.forward.hand import HandModel


def flat(n: int = 1) -> np.ndarray:
    pose = np.zeros((n, 32))
    pose[:, 6] = 1.0
    return pose


@pytest.mark.parametrize("side, mounting", [("right", "nail"), ("left", "along")])
@pytest.mark.parametrize("scale", [0.8, 1.2])
def test_a_scaled_hand_is_the_default_hand_scale_times_larger(side, mounting, scale):
    base = HandModel(side, fingertip_mounting=mounting)
    big = base.scaled(scale)
    assert big.side == side and big.fingertip_mounting == mounting
    pose = flat()
    pose[0, 7:] = np.random.default_rng(1).uniform(0, 30, 25)  # bent fingers: lengths, not the flat layout
    ours, theirs = big.forward(pose), base.forward(pose)
    np.testing.assert_allclose(ours["joints"], scale * theirs["joints"], atol=1e-12)
    np.testing.assert_allclose(ours["marker_positions"][0, 5:], scale * theirs["marker_positions"][0, 5:], atol=1e-12)
    np.testing.assert_allclose(ours["marker_axes"], theirs["marker_axes"], atol=1e-12)
    assert not np.allclose(ours["marker_positions"][0, :5], theirs["marker_positions"][0, :5], atol=1e-4)


def test_scale_one_is_the_default_hand():
    for side in ("right", "left"):
        base = HandModel(side)
        np.testing.assert_array_equal(
            base.scaled(1.0).forward(flat())["marker_positions"], base.forward(flat())["marker_positions"]
        )
