"""Ideal feature tracks (no IO): a random point cloud along the route, projected through the true camera poses
and the calibrated lens (OpenCV ``projectPoints``), with Gaussian pixel noise.

:class:`IdealTracker` has the interface of :class:`vo.frontend.KltTracker` (``tracks``, ``track``,
``replenish``), so :class:`vo.odometry.MonoVO` runs on it unchanged. That separates the VO's geometry
(relative pose, triangulation, scale propagation) from its image front end: any drift left on ideal
tracks is the geometry's own.
"""

from __future__ import annotations

import cv2
import numpy as np

from calibration.camera_model import CameraModel
from fusion.sim.camera import CameraPoses
from vo.config import VoConfig
from vo.frontend import Tracks


def scatter_points(route: np.ndarray, rng: np.random.Generator, per_sample: int = 200, half_width_m: float = 30.0,
                   heights_m: tuple[float, float] = (-6.0, 1.5)) -> np.ndarray:
    """Points uniformly in a box around each route sample (NED: north/east +-``half_width_m``, down within
    ``heights_m`` of the sample)."""
    lo = np.array([-half_width_m, -half_width_m, heights_m[0]])
    hi = np.array([half_width_m, half_width_m, heights_m[1]])
    return np.vstack([c + rng.uniform(lo, hi, (per_sample, 3)) for c in route])


class IdealTracker:
    """Feature tracks of ``points`` seen from ``poses`` (one frame per :meth:`track` call), at most
    ``cfg.max_features``, replenished under ``cfg.redetect_ratio`` of that, like the KLT tracker. A track
    ends when its point leaves the image or the depth range (1-60 m)."""

    def __init__(self, camera: CameraModel, poses: CameraPoses, points: np.ndarray, cfg: VoConfig,
                 noise_px: float, rng: np.random.Generator):
        self.cam, self.poses, self.points, self.cfg = camera, poses, points, cfg
        self.noise_px, self.rng = noise_px, rng
        self.k = -1  # frame index of the current tracks
        self.alive = np.zeros(0, np.int64)
        self.tracks = Tracks.empty()

    def image(self, k: int) -> np.ndarray:
        """A placeholder frame the VO's image checks accept: textured, and never identical to the last one."""
        img = np.random.default_rng(0).integers(0, 256, (self.cam.height, self.cam.width), dtype=np.uint8)
        img[0, 0] = k % 256
        img[0, 1] = (k // 256) % 256
        return img

    def _project(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R, p = self.poses.world_R_cam[self.k], self.poses.world_p_cam[self.k]
        Xc = (self.points[ids] - p) @ R
        z = Xc[:, 2]
        safe = np.where(z[:, None] > 0.5, Xc, [0.0, 0.0, 1.0])  # projectPoints needs points in front
        uv = cv2.projectPoints(safe, np.zeros(3), np.zeros(3), self.cam.K, self.cam.dist)[0].reshape(-1, 2)
        ok = (z > 1.0) & (z < 60.0) & (uv[:, 0] >= 0) & (uv[:, 0] <= self.cam.width - 1) & \
             (uv[:, 1] >= 0) & (uv[:, 1] <= self.cam.height - 1)
        return uv, ok

    def _observe(self) -> None:
        uv, ok = self._project(self.alive)
        self.alive = self.alive[ok]
        noisy = uv[ok] + self.rng.normal(0.0, self.noise_px, (int(ok.sum()), 2))
        self.tracks = Tracks(noisy.astype(np.float32), self.alive.copy())

    def track(self, img: np.ndarray) -> Tracks:
        self.k += 1
        self._observe()
        return self.tracks

    def replenish(self) -> int:
        cfg = self.cfg
        if len(self.alive) >= cfg.redetect_ratio * cfg.max_features:
            return 0
        cand = np.setdiff1d(np.arange(len(self.points)), self.alive)
        _, ok = self._project(cand)
        n = min(cfg.max_features - len(self.alive), int(ok.sum()))
        new = self.rng.choice(cand[ok], n, replace=False) if n > 0 else np.zeros(0, np.int64)
        before = self.tracks
        self.alive = np.concatenate([self.alive, new])
        uv, _ = self._project(new)
        noisy = uv + self.rng.normal(0.0, self.noise_px, uv.shape)
        self.tracks = Tracks(np.vstack([before.pts, noisy.astype(np.float32)]), np.concatenate([before.ids, new]))
        return int(n)


def ideal_vo(scen, cfg: VoConfig, noise_px: float, seed: int = 0):
    """The monocular VO on ideal tracks of the scenario's drive (camera ``scen.camera``): returns the
    :class:`vo.odometry.VoResult` and the true :class:`CameraPoses` at the frame times."""
    from fusion.sim.camera import camera_model, camera_poses
    from fusion.sim.motion import simulate_motion
    from vo.odometry import MonoVO

    motion = simulate_motion(scen.motion, scen.duration_s, scen.imu.rate_hz)
    poses = camera_poses(motion, scen.camera)
    cam = camera_model(scen.camera)
    rng = np.random.default_rng(seed)
    tracker = IdealTracker(cam, poses, scatter_points(poses.world_p_cam[::5], rng), cfg, noise_px, rng)
    vo = MonoVO(cam, cfg, tracker=tracker)
    for k, t in enumerate(poses.t):
        vo.process(float(t), tracker.image(k))
    return vo.out, poses
