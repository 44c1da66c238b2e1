"""Loop closing: geometric verification edge cases."""
from __future__ import annotations


def test_loop_sim3_ransac_rejects_collinear_inliers_instead_of_raising() -> None:
    """Found on a 20-min dive: a loop candidate whose matched points all lie on a line made the
    final Umeyama refit raise and killed the run; it must just not be a loop."""
    import numpy as np

    from vbm.slam.loop_closing import _sim3_ransac

    s = np.linspace(0.0, 1.0, 40)
    A = np.column_stack([s, 2 * s, -s]) + 1.0
    B = 2.0 * A + np.array([0.5, -0.2, 0.1])
    S, inl = _sim3_ransac(A, B, 50, np.full(len(A), 0.01), np.random.default_rng(0))
    assert S is None and not inl.any()
    # a well-spread set still gives the Sim(3)
    A2 = np.random.default_rng(1).normal(size=(40, 3))
    S2, inl2 = _sim3_ransac(A2, 2.0 * A2 + 0.3, 50, np.full(40, 0.01), np.random.default_rng(0))
    assert S2 is not None and inl2.all() and abs(np.cbrt(np.linalg.det(S2[:3, :3])) - 2.0) < 1e-9
