"""Rendered camera images: geometry against OpenCV's projection, calibration round trip, determinism, faults."""

from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest

from fusion.core.frames import FRD_R_CAMOPT, euler_zyx_to_rot
from fusion.sim.camera import board_points, camera_model, render_chessboards
from fusion.sim.config import CameraSimConfig, ChessboardCaptureConfig, load_scenario
from fusion.sim.render import Quad, Renderer, checker_texture, noise_texture
from fusion.sim.simulate import simulate
from fusion.tools.dataset import read_dataset, write_dataset
from fusion.tools.tum import read_tum

SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


def _detect(img, pattern):
    ok, c = cv2.findChessboardCorners(img, pattern)
    assert ok, "marker not found in the rendered image"
    return cv2.cornerSubPix(img, c, (4, 4), (-1, -1), SUBPIX).reshape(-1, 2)


def test_projection_of_a_rendered_marker_matches_opencv():
    """A chessboard marker standing 7 m ahead in a textured street scene, seen through the scenario camera
    (k1 = -0.12, k2 = 0.03, pitched 4 deg down): its detected corners lie where cv2.projectPoints puts the
    world points, within 0.5 px (max) and 0.15 px (mean)."""
    cfg = CameraSimConfig()
    cam = camera_model(cfg)
    rng = np.random.default_rng(3)
    cols, rows, sq = 7, 5, 0.2
    textures = [noise_texture(rng), checker_texture(cols + 1, rows + 1, sq, px_per_square=48)]
    ground = Quad(np.array([-50.0, -50.0, 1.5]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (100.0, 100.0), 0)
    # marker: upright plane facing the camera, 7 m north, centred in front; board x = east, board y = down
    w, h = (cols + 3) * sq, (rows + 3) * sq
    origin = np.array([7.0, -w / 2, -1.8])
    marker = Quad(origin, np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), (w, h), 1)
    b_R_c = euler_zyx_to_rot(0.0, np.radians(-4.0), 0.0) @ FRD_R_CAMOPT
    yaw = np.radians(8.0)
    world_R_cam = euler_zyx_to_rot(yaw, 0.0, 0.0) @ b_R_c
    p_cam = np.array([0.0, 0.3, -1.2])
    img = Renderer(cam, textures, background=200.0).render(world_R_cam, p_cam, [ground, marker])
    img8 = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    found = _detect(img8, (cols, rows))
    # inner corner (i, j) of the texture sits at (2 + i, 2 + j) squares from the quad origin (margin 1 square)
    ii, jj = np.meshgrid(np.arange(cols), np.arange(rows))
    world = origin + ((2 + ii.ravel())[:, None] * sq) * marker.ex + ((2 + jj.ravel())[:, None] * sq) * marker.ey
    cam_R_w = world_R_cam.T
    px, _ = cv2.projectPoints(world, cv2.Rodrigues(cam_R_w)[0], -cam_R_w @ p_cam, cam.K, cam.dist)
    px = px.reshape(-1, 2)
    # findChessboardCorners may start from either end of the grid
    err = min(np.linalg.norm(found - px, axis=1).max(), np.linalg.norm(found[::-1] - px, axis=1).max())
    mean = min(np.linalg.norm(found - px, axis=1).mean(), np.linalg.norm(found[::-1] - px, axis=1).mean())
    print(f"\nmarker corners vs projectPoints: max {err:.3f} px, mean {mean:.3f} px")
    assert err < 0.5
    assert mean < 0.15


def test_opencv_calibrate_camera_recovers_the_rendered_intrinsics():
    """OpenCV's own calibrateCamera on 20 rendered chessboard views: fx, fy, cx, cy within 0.5 %
    (tests the renderer; the project's calibration is tested in test_calibration.py)."""
    cfg = CameraSimConfig()
    board = ChessboardCaptureConfig()
    views = render_chessboards(cfg, board, np.random.default_rng(1))
    img = [cv2.cornerSubPix(v.image, cv2.findChessboardCorners(v.image, board.inner_corners)[1], (5, 5), (-1, -1),
                            SUBPIX) for v in views]
    obj = [board_points(board).astype(np.float32)] * len(views)
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, (cfg.width, cfg.height), None, None)
    true = camera_model(cfg).K
    for (i, j) in ((0, 0), (1, 1), (0, 2), (1, 2)):
        assert abs(K[i, j] - true[i, j]) / true[i, j] < 0.005, (i, j, K[i, j], true[i, j])
    assert abs(dist.ravel()[0] - cfg.distortion[0]) < 0.01
    assert rms < 0.1
    # the renderer's corners agree with the true projection of each view
    worst = max(np.abs(c.reshape(-1, 2) - v.corners_px).max() for c, v in zip(img, views))
    assert worst < 0.5


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory):
    scen = load_scenario("urban-loop", {"duration_s": 3.0, "camera": {"enabled": True, "rate_hz": 10.0},
                                        "faults": [{"kind": "camera_blank", "t0_s": 1.0, "t1_s": 1.3},
                                                   {"kind": "camera_blur", "t0_s": 2.0, "t1_s": 2.3}]})
    out = tmp_path_factory.mktemp("sim") / "cam"
    ds, _ = simulate(scen, seed=5)
    write_dataset(ds, out)
    return scen, out


def test_camera_stream_is_a_valid_dataset_with_true_camera_poses(camera_dataset):
    scen, out = camera_dataset
    ds = read_dataset(out)
    cam = ds.recording.streams["cam0"]
    assert len(cam) == 31
    img = cv2.imread(str(out / cam.image_path[5]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (480, 640) and img.dtype == np.uint8
    assert img.std() > 20  # textured, not blank
    t, p, q = read_tum(out / "ground_truth_cam0.tum")
    np.testing.assert_allclose(t, cam.stamp_s)
    # camera centre = body position + R * lever arm at the frame times
    gt = ds.recording.ground_truth
    from fusion.core.frames import quat_wxyz_to_rot

    k = np.searchsorted(gt.stamp_s, t[6])
    assert gt.stamp_s[k] == pytest.approx(t[6])  # 0.6 s is on the 100 Hz grid
    expect = gt.ned_p_body[k] + quat_wxyz_to_rot(gt.ned_q_body[k]) @ np.array(scen.camera.position_m)
    np.testing.assert_allclose(p[6], expect, atol=1e-6)


def test_camera_faults_are_blank_and_blurred_frames_with_labels(camera_dataset):
    scen, out = camera_dataset
    ds = read_dataset(out)
    cam = ds.recording.streams["cam0"]
    imgs = [cv2.imread(str(out / r), cv2.IMREAD_GRAYSCALE).astype(float) for r in cam.image_path]
    blank = imgs[11]  # t = 1.1 s
    assert blank.mean() < 5 and blank.std() < 3  # black + sensor noise
    sharp, blurred = imgs[19], imgs[21]
    lap = lambda im: cv2.Laplacian(im, cv2.CV_64F).var()  # noqa: E731
    assert lap(blurred) < 0.2 * lap(sharp)
    labels = {(lab.kind, round(lab.t0_s, 3), round(lab.t1_s, 3)) for lab in ds.meta.labels}
    assert ("fault:camera_blank", 1.0, 1.3) in labels and ("fault:camera_blur", 2.0, 2.3) in labels


def _digest(folder) -> str:
    h = hashlib.sha256()
    for f in sorted(p for p in folder.rglob("*") if p.is_file()):
        h.update(f.relative_to(folder).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def test_images_are_deterministic(tmp_path):
    scen = load_scenario("urban-loop", {"duration_s": 0.5, "camera": {"enabled": True}})
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        write_dataset(simulate(scen, seed=seed)[0], tmp_path / name)
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b")
    a = cv2.imread(str(tmp_path / "a" / "cam0" / "000003.png"), 0).astype(int)
    c = cv2.imread(str(tmp_path / "c" / "cam0" / "000003.png"), 0).astype(int)
    assert np.abs(a - c).mean() > 1.0  # other noise and another world
