"""mls.PreparedMLS: the rest-space work done once, the same results as mls.deform."""

import numpy as np
import pytest

from neuralmls.runtime import mls


@pytest.mark.parametrize("mode", ["rigid", "similarity", "affine"])
def test_prepared_equals_deform_for_several_poses(mode):
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (20000, 3))
    p = rng.uniform(-1, 1, (7, 3))
    d = np.linalg.norm(x[:, None] - p[None], axis=2)
    w = np.exp(-d / 0.1)
    prep = mls.PreparedMLS(x, w, p, mode, threads=2)
    out = np.empty((len(x), 3))
    for scale in (0.0, 0.05, 0.3):
        q = p + rng.normal(scale=scale, size=p.shape) + 2.0
        got = prep.deform(q, out=out)
        assert got is out
        np.testing.assert_allclose(got, mls.deform(x, w, p, q, mode=mode, solver="numpy"),
                                   rtol=0, atol=1e-12)


def test_prepared_checks_targets_and_mode():
    p = np.eye(3)
    prep = mls.PreparedMLS(np.zeros((4, 3)), np.ones((4, 3)), p)
    with pytest.raises(ValueError, match="targets"):
        prep.deform(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="unknown MLS mode"):
        mls.PreparedMLS(np.zeros((4, 3)), np.ones((4, 3)), p, mode="warp")
