"""Monocular VO on rendered sequences (exact truth) and on real KITTI / EuRoC images; robustness; the CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter

import cv2
import numpy as np
import pytest

from calibration.camera_model import read_camera_yaml
from fusion.core.alignment import umeyama
from fusion.core.frames import quat_wxyz_to_rot, rotation_angle
from fusion.core.metrics import Align, evaluate
from fusion.sim.config import load_scenario
from fusion.sim.simulate import simulate
from fusion.tools.dataset import read_dataset, write_dataset
from fusion.tools.tum import read_tum
from fusion.tools.vo_run import body_R_cam, body_trajectory, read_vo_measurements, run_vo
from vo.config import VoConfig
from vo.odometry import STATUSES, MonoVO

from conftest import SHARED as DATA  # noqa: E402  (../shared/data, or $FUSION_SHARED_DATA)
from conftest import evo_ape  # noqa: E402
KITTI = DATA / "kitti06_clip"
EUROC = DATA / "euroc_v1_01_micro"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """20 s of urban loop at 15 fps: 5 s standstill, acceleration, 50 km/h, the first 90 deg turn."""
    scen = load_scenario("urban-loop", {"duration_s": 20.0, "camera": {"enabled": True, "rate_hz": 15.0}})
    out = tmp_path_factory.mktemp("vo") / "sim"
    write_dataset(simulate(scen, seed=11)[0], out)
    ds = read_dataset(out)
    res, sensor = run_vo(ds, VoConfig())
    t, p, q = read_tum(out / "ground_truth_cam0.tum")
    return ds, res, t, p, quat_wxyz_to_rot(q)


def test_sim_relative_rotation_and_direction_errors(sim):
    """Per keyframe with a measurement: rotation error < 0.1 deg and direction error < 1.5 deg (95 %)."""
    ds, res, t, p, R = sim
    rot_err, dir_err = [], []
    for m in res.measurements:
        if m.status != "ok":
            continue
        i, j = np.searchsorted(t, m.stamp_from_s), np.searchsorted(t, m.stamp_s)
        true_R = R[i].T @ R[j]
        true_t = R[i].T @ (p[j] - p[i])
        est_R = quat_wxyz_to_rot(np.asarray(m.c0_q_c1))
        rot_err.append(np.degrees(rotation_angle(true_R.T @ est_R)))
        u = np.asarray(m.c0_t_c1) / np.linalg.norm(m.c0_t_c1)
        dir_err.append(np.degrees(np.arccos(np.clip(u @ true_t / np.linalg.norm(true_t), -1, 1))))
    r95, d95 = np.percentile(rot_err, 95), np.percentile(dir_err, 95)
    print(f"\nsim: {len(rot_err)} keyframes, rotation error p95 {r95:.3f} deg, direction error p95 {d95:.2f} deg")
    assert len(rot_err) > 50
    assert r95 < 0.1
    assert d95 < 1.5


def test_sim_sim3_ate_and_standstill(sim):
    """Sim(3)-aligned camera ATE < 0.5 m over the ~140 m drive; the first 5 s are reported as standstill."""
    ds, res, t, p, R = sim
    T = np.array(res.poses_t)
    P = np.array(res.poses_p)
    G = p[np.searchsorted(t, T)]
    S = umeyama(P, G, with_scale=True)
    ate = float(np.sqrt(np.mean(np.sum((S.apply(P) - G) ** 2, 1))))
    path = float(np.linalg.norm(np.diff(G, axis=0), axis=1).sum())
    print(f"\nsim: Sim(3) ATE {ate:.3f} m over {path:.0f} m")
    assert path > 100
    assert ate < 0.5
    early = [q.status for q in res.quality if q.keyframe and 0.5 < q.t < 4.5]
    assert early and all(s == "standstill" for s in early)
    assert all(q.status in STATUSES for q in res.quality)


def _ate(ds, res, sensor):
    from fusion.core.frames import rot_to_quat_wxyz

    gt = ds.recording.ground_truth
    t, p, R = body_trajectory(res, body_R_cam(sensor))
    return evaluate(t, p, rot_to_quat_wxyz(R), gt.stamp_s, gt.ned_p_body, gt.ned_q_body, align=Align.SIM3,
                    level=False)


@pytest.fixture(scope="module")
def kitti(tmp_path_factory):
    if not KITTI.is_dir():
        pytest.skip("../shared/data/kitti06_clip not present")
    from fusion.tools.readers import kitti_odometry

    out = tmp_path_factory.mktemp("k06") / "ds"
    write_dataset(kitti_odometry.convert(KITTI), out)
    return read_dataset(out)


@pytest.mark.parametrize("backend,ate_bound", [("opencv", 0.04), ("pycolmap", 0.07)])
def test_real_kitti06_clip(kitti, backend, ate_bound):
    """51 frames, ~60 m, own scale propagation (no ground-truth scale). Sim(3) ATE with the full rotation (the
    VO's world is its first camera frame; evo's figure, checked here) under ``ate_bound``: the textbook recipe
    reaches 0.043 m only with the truth's scale at each frame (``scripts/bench.py vo_kitti06``). Rotation from
    the start < 1.2 deg (no alignment: on this straight path the alignment's roll is loosely determined)."""
    from fusion.core.frames import rot_to_quat_wxyz

    res, sensor = run_vo(kitti, VoConfig(backend=backend))
    m = _ate(kitti, res, sensor)
    rot = m["rotation_from_start_deg"]["rmse"]
    print(f"\nKITTI 06 clip ({backend}): ATE {m['ate']['rmse']:.3f} m, rotation from the start {rot:.2f} deg")
    assert Counter(q.status for q in res.quality)["ok"] >= 48
    assert m["ate"]["rmse"] < ate_bound
    assert rot < 1.2
    gt = kitti.recording.ground_truth
    t, p, R = body_trajectory(res, body_R_cam(sensor))
    j = np.searchsorted(gt.stamp_s, t)
    evo = evo_ape(t, gt.ned_p_body[j], gt.ned_q_body[j], p, rot_to_quat_wxyz(R))[0]
    assert m["ate"]["rmse"] == pytest.approx(evo["rmse"], abs=1e-6)


@pytest.mark.skipif(not EUROC.is_dir(), reason="../shared/data/euroc_v1_01_micro not present")
def test_real_euroc_micro_is_a_standstill(tmp_path):
    """The first 95 EuRoC V1_01 frames: the drone sits still (the truth moves 1.7 cm in total, 0.15 deg).
    The VO must say so, not invent motion: every keyframe is a standstill, rotation error < 0.3 deg."""
    from fusion.tools.readers import euroc

    write_dataset(euroc.convert(EUROC), tmp_path / "e")
    ds = read_dataset(tmp_path / "e")
    res, sensor = run_vo(ds, VoConfig())
    kf = [q.status for q in res.quality if q.keyframe and q.status != "first"]
    assert kf and all(s == "standstill" for s in kf), Counter(kf)
    # (an aligned ATE is meaningless on a trajectory that does not move: compare the net rotation instead)
    gt = ds.recording.ground_truth
    i0, i1 = np.searchsorted(gt.stamp_s, [res.poses_t[0], res.poses_t[-1]])
    Rg = quat_wxyz_to_rot(gt.ned_q_body[[i0, i1]])
    b = body_R_cam(sensor)
    est = b @ res.poses_R[0].T @ res.poses_R[-1] @ b.T
    err = np.degrees(rotation_angle((Rg[0].T @ Rg[1]).T @ est))
    print(f"\nEuRoC micro: {len(kf)} standstill keyframes, net rotation error {err:.3f} deg")
    assert err < 0.3


def test_robustness_statuses(kitti):
    """Blank, repeated, exposure-changed and wrong-size frames give a status, never an exception."""
    cam = read_camera_yaml(kitti.root / "cam0_calibration.yaml")
    imgs = [cv2.imread(str(kitti.root / r), cv2.IMREAD_GRAYSCALE) for r in kitti.recording.streams["cam0"].image_path[:8]]
    vo = MonoVO(cam, VoConfig())
    seq = [(imgs[0], "first"), (imgs[1], "ok"), (imgs[1], "repeated_frame"), (np.zeros_like(imgs[2]), "blank"),
           (imgs[2], "ok"), (cv2.convertScaleAbs(imgs[3], alpha=0.45, beta=10), "ok"), (imgs[4][:200], "wrong_size"),
           (None, "unreadable"), (imgs[4], "ok")]
    got = [vo.process(0.1 * k, img).status for k, (img, _) in enumerate(seq)]
    assert got == [s for _, s in seq]
    assert vo.out.quality[5].exposure_change
    assert len(vo.out.measurements) == 4


def test_fusion_vo_cli_and_run_consume_it(kitti, tmp_path):
    out = tmp_path / "vo"
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "vo", str(kitti.root), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    for f in ("vo_trajectory.tum", "vo_body.tum", "vo_trajectory.csv", "vo_measurements.csv", "vo_quality.csv"):
        assert (out / f).is_file()
    # the body trajectory against the dataset's truth, with the full rotation fitted (the VO's frame is not level)
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "evaluate", str(out / "vo_body.tum"),
                        str(kitti.root / "ground_truth.tum"), "--align", "sim3", "--free-frame", "--json",
                        str(tmp_path / "m.json")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["align"] == "sim3" and m["ate"]["rmse"] < 0.04 and m["rotation_from_start_deg"]["rmse"] < 1.2
    ms = read_vo_measurements(out)
    assert len(ms) == 50 and all(m.status == "ok" for m in ms)
    t, p, _ = read_tum(out / "vo_trajectory.tum")
    assert len(t) == 51 and np.linalg.norm(p[-1]) > 10  # ~1 unit per frame at the first step's scale
    r = subprocess.run([sys.executable, "-m", "fusion.cli", "vo", str(kitti.root), "--out", str(out), "--backend", "x"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr and "backend" in r.stderr


def test_a_wrong_rotation_is_refused_as_implausible(kitti, monkeypatch):
    """An essential-matrix solution whose rotation is 15 deg off (what a degenerate sample gives) makes the
    rotation-compensated parallax far larger than the flow: retried, then refused with its status."""
    import vo.odometry as odo
    from fusion.core.frames import rot_z
    from vo.geometry import RelativePose

    cam = read_camera_yaml(kitti.root / "cam0_calibration.yaml")
    imgs = [cv2.imread(str(kitti.root / r), cv2.IMREAD_GRAYSCALE) for r in kitti.recording.streams["cam0"].image_path[:3]]
    real = odo.relative_pose

    def wrong(pa, pb, K, *a, **k):
        rel = real(pa, pb, K, *a, **k)
        return RelativePose(rot_z(np.radians(15.0)) @ rel.R, rel.t, rel.inliers)

    vo = MonoVO(cam, VoConfig())
    assert vo.process(0.0, imgs[0]).status == "first"
    assert vo.process(0.1, imgs[1]).status == "ok"
    monkeypatch.setattr(odo, "relative_pose", wrong)
    q = vo.process(0.2, imgs[2])
    assert q.status == "implausible_motion" and q.parallax_px > 2 * q.flow_px + 5
    assert vo.out.measurements[-1].status == "implausible_motion"


def test_geometry_on_ideal_tracks():
    """The VO's geometry alone, on ideal tracks of the 40 s rendered loop's drive (random points, true poses,
    the calibrated lens): exact without noise; with 0.3 px the Sim(3) ATE stays under 0.6 m over ~400 m
    and the scale of the second half within 3 % of the first half's (noise makes it shrink: 1 % here)."""
    from fusion.core.alignment import umeyama
    from fusion.sim.config import load_scenario
    from fusion.sim.tracks import ideal_vo

    scen = load_scenario("urban-loop", {"duration_s": 40.0, "camera": {"enabled": True, "rate_hz": 15.0}})
    for noise, ate_bound, scale_bound in ((0.0, 0.1, 0.005), (0.3, 0.6, 0.03)):
        res, poses = ideal_vo(scen, VoConfig(), noise, seed=0)
        P = np.array(res.poses_p)
        j = np.searchsorted(poses.t, np.array(res.poses_t) - 1e-9)
        G = poses.world_p_cam[j]
        ate = np.sqrt(np.mean(np.sum((umeyama(P, G, with_scale=True).apply(P) - G) ** 2, 1)))
        half = len(P) // 2
        s1, s2 = (umeyama(P[sl], G[sl], with_scale=True).scale for sl in (slice(0, half), slice(half, None)))
        print(f"\nideal tracks, {noise} px: ATE {ate:.3f} m over {np.linalg.norm(np.diff(G, axis=0), axis=1).sum():.0f} m,"
              f" scale second/first half {s2 / s1:.4f}")
        assert np.allclose(poses.t[j], res.poses_t)
        assert Counter(q.status for q in res.quality if q.keyframe)["ok"] > 150
        assert ate < ate_bound and abs(s2 / s1 - 1) < scale_bound
