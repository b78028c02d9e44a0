"""fusion.core.rows.GrowingRows: the growing table the IMU buffer of a session's start and the service's
trajectories are kept in."""

import numpy as np

from fusion.core.rows import GrowingRows


def test_rows_grow_past_their_capacity_and_give_back_each_part_exactly():
    rng = np.random.default_rng(0)
    t = np.arange(1000) * 0.01
    p, q = rng.standard_normal((1000, 3)), rng.standard_normal((1000, 4))
    rows = GrowingRows((1, 3, 4), capacity=16)  # (doubles 6 times)
    for i in range(1000):
        rows.append(t[i], p[i], q[i])
    assert len(rows) == 1000
    ct, cp, cq = rows.columns()
    assert ct.shape == (1000,) and np.array_equal(ct, t)
    assert np.array_equal(cp, p) and np.array_equal(cq, q)
    rows.drop_before(2.5)  # (the first column is a time)
    assert len(rows) == 750 and rows.columns()[0][0] == t[250] and np.array_equal(rows.columns()[1], p[250:])
