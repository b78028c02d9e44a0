"""Metrics: closed forms and a cross-check against evo (the reference implementation users know)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import evo_ape

from fusion.core import metrics as M
from fusion.core.frames import euler_zyx_to_rot, rot_to_quat_wxyz


def _traj(n=400, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    yaw = np.cumsum(rng.normal(0, 0.02, n))
    p = np.column_stack([np.cumsum(np.cos(yaw)), np.cumsum(np.sin(yaw)), 0.1 * np.sin(t / 5)])
    q = rot_to_quat_wxyz(euler_zyx_to_rot(yaw, 0.01 * np.sin(t), 0.01 * np.cos(t)))
    return t, p, q


def _perturb(t, p, q, seed=1, scale=1.0):
    rng = np.random.default_rng(seed)
    R = euler_zyx_to_rot(0.3, 0.02, -0.01)
    pe = scale * (p @ R.T) + np.array([5.0, -3.0, 1.0]) + rng.normal(0, 0.2, p.shape)
    qe = rot_to_quat_wxyz(R @ M.quat_wxyz_to_rot(q) @ euler_zyx_to_rot(*rng.normal(0, 0.01, (3, len(t)))))
    return pe, qe


def test_alignment_removes_a_rigid_transform_exactly():
    t, p, q = _traj()
    R = euler_zyx_to_rot(0.7, 0.0, 0.0)
    pe = (p - np.array([1.0, 2.0, 0.0])) @ R.T
    qe = rot_to_quat_wxyz(R @ M.quat_wxyz_to_rot(q))
    for mode in ("se3", "posyaw"):
        out = M.evaluate(t, pe, qe, t, p, q, align=mode)
        assert out["ate"]["rmse"] < 1e-9 and out["ate"]["rotation_deg"]["max"] < 1e-5
    assert M.evaluate(t, pe, qe, t, p, q, align="none")["ate"]["rmse"] > 1.0


def test_association_interpolates_the_reference():
    t, p, q = _traj()
    te = t[:-1] + 0.05  # halfway between reference samples
    pe = 0.5 * (p[:-1] + p[1:])
    out = M.associate(te, pe, q[:-1], t, p, q, 0.1)
    assert len(out.t) == len(te) and np.abs(out.ref_p - pe).max() < 1e-12
    assert len(M.associate(te + 100.0, pe, q[:-1], t, p, q, 0.1).t) == 0


@pytest.mark.parametrize("mode,evo_flags", [("none", (False, False)), ("se3", (True, False)), ("sim3", (True, True))])
def test_ate_and_rpe_equal_evo(mode, evo_flags):
    from evo.core import metrics as em

    t, p, q = _traj()
    pe, qe = _perturb(t, p, q, scale=1.05 if mode == "sim3" else 1.0)
    ours = M.evaluate(t, pe, qe, t, p, q, align=mode, rpe_delta_m=10.0)
    align, scale = evo_flags
    st, ref, est = evo_ape(t, p, q, pe, qe, align, scale)
    for k in ("rmse", "mean", "median", "max"):
        assert ours["ate"][k] == pytest.approx(st[k], abs=1e-6)
    rpe = em.RPE(em.PoseRelation.translation_part, delta=10.0, delta_unit=em.Unit.meters, all_pairs=False,
                 pairs_from_reference=True)
    rpe.process_data((ref, est))
    # pairs by the path length of the reference (evo_rpe --pairs_from_reference), on the same samples
    assert ours["rpe"]["translation"]["rmse"] == pytest.approx(rpe.get_statistic(em.StatisticsType.rmse), abs=1e-6)


def test_nees_of_a_consistent_error_is_its_dimension():
    rng = np.random.default_rng(0)
    P = np.array([[4.0, 1.0], [1.0, 2.0]])
    e = rng.multivariate_normal(np.zeros(2), P, 20000)
    assert M.nees(e, np.broadcast_to(P, (len(e), 2, 2))).mean() == pytest.approx(2.0, rel=0.03)


def test_a_tilted_frame_on_a_straight_path_needs_level_false():
    """A straight 60 m path whose estimate lives in a frame tilted by 0.3 deg (a VO's first camera): the
    yaw-only fallback for level estimates cannot remove the tilt; ``level=False`` fits it away and equals
    evo's Sim(3). The rotation from the start ignores the frames altogether."""
    rng = np.random.default_rng(3)
    t = np.arange(51) * 0.1
    p = np.column_stack([1.2 * np.arange(51), 0.02 * np.sin(t), np.zeros(51)])
    q = rot_to_quat_wxyz(euler_zyx_to_rot(0.01 * np.sin(t), np.zeros(51), np.zeros(51)))
    tilt = euler_zyx_to_rot(0.2, np.radians(0.3), 0.0)
    pe = 0.8 * p @ tilt.T + rng.normal(0, 0.005, p.shape)
    qe = rot_to_quat_wxyz(tilt @ M.quat_wxyz_to_rot(q))
    level = M.evaluate(t, pe, qe, t, p, q, align="sim3")
    free = M.evaluate(t, pe, qe, t, p, q, align="sim3", level=False)
    assert level["align"] == "sim3-yaw" and free["align"] == "sim3"
    assert level["ate"]["vertical"]["rmse"] > 0.05  # 0.3 deg over +-30 m, about 0.09 m RMS
    assert free["ate"]["rmse"] < 0.012
    assert free["ate"]["rmse"] == pytest.approx(evo_ape(t, p, q, pe, qe)[0]["rmse"], abs=1e-9)
    assert free["rotation_from_start_deg"]["max"] < 1e-4 and level["rotation_from_start_deg"]["max"] < 1e-4


def test_ate_per_window_splits_the_error_under_the_one_alignment():
    """An error confined to one 10 s window shows there only, split into horizontal and vertical; the windows'
    mean squares, weighted by their counts, give the whole trajectory's ATE."""
    t, p, q = _traj()  # 40 s at 10 Hz
    pe = p.copy()
    bad = (t >= 10.0) & (t < 20.0)
    pe[bad] += np.array([0.3, 0.4, 1.2])
    out = M.evaluate(t, pe, q, t, p, q, align="none", window_s=10.0)
    w = out["ate_windows"]
    assert [x["n"] for x in w] == [100] * 4 and w[1]["t0_s"] == pytest.approx(10.0)
    assert w[1]["rmse"] == pytest.approx(1.3) and w[1]["horizontal"] == pytest.approx(0.5)
    assert w[1]["vertical"] == pytest.approx(1.2)
    assert max(w[k]["rmse"] for k in (0, 2, 3)) < 1e-12
    total = np.sqrt(sum(x["n"] * x["rmse"] ** 2 for x in w) / sum(x["n"] for x in w))
    assert total == pytest.approx(out["ate"]["rmse"])
