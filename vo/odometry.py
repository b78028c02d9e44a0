"""Monocular visual odometry (no IO): frames in, relative motions between keyframes and a quality record out.

Per frame: checks (size, blank, repeated), normalisation, tracking (KLT) or matching (ORB) against the
last keyframe. A keyframe is taken when the median flow since the last one exceeds
``keyframe_parallax_px``, when too many tracks are lost, or after ``max_keyframe_interval_s``. At a
keyframe the essential matrix (OpenCV or pycolmap backend) gives the rotation and the translation
direction. Then:

- **degenerate** when the rotation-compensated parallax is under ``min_parallax_px``: ``standstill``
  (the raw flow is tiny too) or ``pure_rotation`` (rotation from the homography); the direction is not
  reported;
- **scale.** Each track keeps the ray of the keyframe where it was born. After a step, a track's landmark
  is the midpoint of that first ray and its current one (the longest baseline it has), kept when the rays
  meet at ``min_triangulation_deg`` or more. The next step's length ``s`` puts the new camera centre
  ``p_A + s d`` on the rays towards those landmarks (1-D least squares per landmark, median over them), so
  successive translations share one unknown scale, which drifts slowly instead of resetting at every
  keyframe. With fewer than ``min_scale_points`` landmarks the last step's length is carried
  (``scale_carried``).

Covariance (a heuristic, stated): rotation ``sigma = 1.5 s_px / (f sqrt(n))`` per axis; direction
``sigma = 1.5 s_px / (sqrt(n) parallax_px)``, with ``n`` inliers and ``s_px = pixel_sigma_px``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.camera_model import CameraModel
from fusion.core.frames import rot_to_quat_wxyz
from fusion.core.measurements import VoMeasurement, VoStatus
from vo.config import Matcher, VoConfig
from vo.frontend import KltTracker, OrbMatcher, normalize
from vo.geometry import relative_pose, rotation_compensated_parallax, undistort_px

STATUSES: dict[VoStatus, str] = {
    VoStatus.OK: "keyframe with a relative motion (rotation + direction at VO scale)",
    VoStatus.TRACKING: "frame tracked, not a keyframe (no measurement)",
    VoStatus.FIRST: "first frame: features detected",
    VoStatus.STANDSTILL: "no parallax and no flow: the camera is at rest (rotation = identity, no direction)",
    VoStatus.PURE_ROTATION: "no parallax but flow: rotation only (from the homography), no direction",
    VoStatus.TOO_FEW_TRACKS: "tracking lost (fewer than min_tracked): re-initialised at this frame",
    VoStatus.TOO_FEW_INLIERS: "essential matrix failed or has fewer than min_inliers: re-initialised at this frame",
    VoStatus.IMPLAUSIBLE_MOTION: "the estimated rotation explains the flow worse than no rotation (a degenerate essential "
                          "matrix, also after a RANSAC retry): re-initialised at this frame",
    VoStatus.SCALE_CARRIED: "keyframe with a relative motion whose length is carried from the last step (fewer than "
                     "min_scale_points landmarks); vo_quality.csv only, the measurement's status is ok",
    VoStatus.BLANK: "image without texture (std < 2 grey levels): skipped",
    VoStatus.REPEATED_FRAME: "identical to the previous image: skipped",
    VoStatus.WRONG_SIZE: "image size differs from the calibration: skipped",
    VoStatus.UNREADABLE: "image file missing or not decodable: skipped",
}


@dataclass
class FrameQuality:
    t: float
    status: str
    tracked: int = 0
    new_features: int = 0
    flow_px: float = float("nan")
    keyframe: bool = False
    inliers: int = 0
    inlier_ratio: float = float("nan")
    parallax_px: float = float("nan")
    scale_ratio: float = float("nan")
    scale_points: int = 0
    exposure_change: bool = False
    ms_track: float = 0.0
    ms_geometry: float = 0.0
    ms_detect: float = 0.0


@dataclass
class _Keyframe:
    t: float
    ids: np.ndarray
    raw: np.ndarray  # (N, 2) distorted pixels
    R: np.ndarray  # world_R_cam
    p: np.ndarray  # world_p_cam
    orb: tuple | None = None


@dataclass
class VoResult:
    measurements: list[VoMeasurement] = field(default_factory=list)
    quality: list[FrameQuality] = field(default_factory=list)
    poses_t: list[float] = field(default_factory=list)  # keyframe times
    poses_R: list[np.ndarray] = field(default_factory=list)  # world_R_cam (world = first camera frame)
    poses_p: list[np.ndarray] = field(default_factory=list)  # world_p_cam, VO scale


class MonoVO:
    def __init__(self, camera: CameraModel, cfg: VoConfig = VoConfig(), camera_id: str = "cam0",
                 tracker: KltTracker | None = None):
        """``tracker``: another source of tracks with the KLT tracker's interface (the simulator's ideal
        tracks, :class:`fusion.sim.tracks.IdealTracker`); default: KLT on the images (matcher ``klt``)."""
        self.cam, self.cfg, self.camera_id = camera, cfg, camera_id
        self.K = camera.K
        self.f = 0.5 * (camera.fx + camera.fy)
        if tracker is None and cfg.matcher == Matcher.KLT:
            tracker = KltTracker(cfg, (camera.height, camera.width))
        self.klt = tracker
        self.orb = OrbMatcher(cfg) if cfg.matcher == Matcher.ORB and self.klt is None else None
        self.kf: _Keyframe | None = None
        self.landmarks: dict[int, tuple[np.ndarray, float]] = {}  # id -> (world point at VO scale, its rays' angle)
        self.first_obs: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # id -> (camera centre, unit ray) at its first keyframe
        self.last_step = 1.0
        self.scaled_once = False
        self._prev_img = None
        self._prev_mean = None
        self._next_orb_id = 0
        self.out = VoResult()

    # ------------------------------------------------------------------------------------------ helpers
    def _add_pose(self, t, R, p):
        self.out.poses_t.append(float(t))
        self.out.poses_R.append(R.copy())
        self.out.poses_p.append(p.copy())

    def _measure(self, t0, t1, c0_R_c1, c0_t_c1, status, q: FrameQuality, unit: bool, n_inl: int, parallax: float):
        s_px = self.cfg.pixel_sigma_px
        n = max(n_inl, 1)
        s_rot = 1.5 * s_px / (self.f * np.sqrt(n))
        s_dir = 1.5 * s_px / (np.sqrt(n) * max(parallax, 1e-3)) if np.isfinite(parallax) else np.pi
        length = float(np.linalg.norm(c0_t_c1))
        cov = np.diag([s_rot**2] * 3 + [(s_dir * max(length, 1e-9)) ** 2] * 3)
        self.out.measurements.append(VoMeasurement(
            float(t0), float(t1), tuple(map(float, rot_to_quat_wxyz(c0_R_c1))), tuple(map(float, c0_t_c1)), unit,
            tuple(map(float, cov.ravel())), int(q.tracked), float(q.inlier_ratio), float(parallax), status,
            self.camera_id))

    def _current_features(self) -> tuple[np.ndarray, np.ndarray, tuple | None]:
        """(ids, raw pixels, orb features) of the current frame, to become a keyframe."""
        if self.klt is not None:
            return self.klt.tracks.ids.copy(), self.klt.tracks.pts.copy(), None
        feats = self._orb_cur
        ids = self._orb_ids
        return ids, feats[0], feats

    def _new_keyframe(self, t, R, p, q: FrameQuality):
        t0 = time.perf_counter()
        if self.klt is not None:
            q.new_features = self.klt.replenish()
        q.ms_detect += 1000 * (time.perf_counter() - t0)
        ids, raw, orb = self._current_features()
        self.kf = _Keyframe(float(t), ids, raw, R.copy(), p.copy(), orb)
        alive = set(ids.tolist())
        self.landmarks = {k: v for k, v in self.landmarks.items() if k in alive}
        self.first_obs = {k: v for k, v in self.first_obs.items() if k in alive}
        new = [k for k, i in enumerate(ids) if int(i) not in self.first_obs]
        if new:  # tracks born at this keyframe: their first ray
            rays = self._rays(undistort_px(raw[new], self.cam), R)
            for k, r in zip(new, rays):
                self.first_obs[int(ids[k])] = (p.copy(), r)

    # ------------------------------------------------------------------------------------------- frames
    def process(self, t: float, image: np.ndarray | None) -> FrameQuality:
        q = self._process(float(t), image)
        self.out.quality.append(q)
        return q

    def _process(self, t: float, image: np.ndarray | None) -> FrameQuality:
        cfg = self.cfg
        if image is None:
            return FrameQuality(t, VoStatus.UNREADABLE)
        if image.shape[0] != self.cam.height or image.shape[1] != self.cam.width:
            return FrameQuality(t, VoStatus.WRONG_SIZE)
        img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            img = cv2.convertScaleAbs(img)
        mean, std = cv2.meanStdDev(img)
        if float(std[0, 0]) < 2.0:
            return FrameQuality(t, VoStatus.BLANK)
        if self._prev_img is not None and np.array_equal(img, self._prev_img):
            return FrameQuality(t, VoStatus.REPEATED_FRAME)
        exposure = self._prev_mean is not None and abs(float(mean[0, 0]) - self._prev_mean) > 0.3 * max(self._prev_mean, 1.0)
        self._prev_img, self._prev_mean = img, float(mean[0, 0])
        work = normalize(img) if cfg.normalize_images else img
        q = FrameQuality(t, VoStatus.TRACKING, exposure_change=exposure)

        t0 = time.perf_counter()
        if self.klt is not None:
            tracks = self.klt.track(work)
            q.tracked = len(tracks)
        else:
            self._orb_cur = self.orb.features(work)
            q.tracked = len(self._orb_cur[0])
        q.ms_track = 1000 * (time.perf_counter() - t0)

        if self.kf is None:  # first frame
            R, p = np.eye(3), np.zeros(3)
            if self.orb is not None:
                self._orb_ids = np.arange(self._next_orb_id, self._next_orb_id + q.tracked)
                self._next_orb_id += q.tracked
            self._new_keyframe(t, R, p, q)
            self._add_pose(t, R, p)
            q.status, q.keyframe = VoStatus.FIRST, True
            return q

        # correspondences keyframe -> current
        t0 = time.perf_counter()
        kf = self.kf
        if self.klt is not None:
            ids = self.klt.tracks.ids
            pos = {int(i): k for k, i in enumerate(kf.ids)}
            sel = np.array([k for k, i in enumerate(ids) if int(i) in pos], int)
            common = ids[sel]
            pa_raw = kf.raw[[pos[int(i)] for i in common]] if len(sel) else np.zeros((0, 2), np.float32)
            pb_raw = self.klt.tracks.pts[sel] if len(sel) else np.zeros((0, 2), np.float32)
        else:
            pa_raw, pb_raw, ia, ib = self._orb_match(kf.orb, self._orb_cur)
            common = kf.ids[ia]
            # the current frame's features inherit the ids of their keyframe matches
            self._orb_ids = np.arange(self._next_orb_id, self._next_orb_id + len(self._orb_cur[0]))
            self._next_orb_id += len(self._orb_cur[0])
            self._orb_ids[ib] = common
        q.flow_px = float(np.median(np.linalg.norm(pb_raw - pa_raw, axis=1))) if len(common) else float("nan")
        n_kf = max(len(kf.ids), 1)
        if len(common) < cfg.min_tracked:
            return self._reset(t, q, VoStatus.TOO_FEW_TRACKS)
        due = (q.flow_px > cfg.keyframe_parallax_px or len(common) < cfg.keyframe_min_tracked_ratio * n_kf
               or t - kf.t >= cfg.max_keyframe_interval_s)
        if not due:
            q.ms_geometry = 1000 * (time.perf_counter() - t0)
            return q
        if q.flow_px < cfg.standstill_flow_px:
            return self._standstill(t, q, t0, len(common))
        pa, pb = undistort_px(pa_raw, self.cam), undistort_px(pb_raw, self.cam)
        rel = relative_pose(pa, pb, self.K, cfg.backend, cfg.ransac_threshold_px, cfg.ransac_confidence,
                            refine_pose=cfg.refine_pose)
        if (rel is None or rel.inliers.sum() < cfg.min_inliers) and q.flow_px < cfg.min_parallax_px:
            return self._standstill(t, q, t0, len(common))  # sub-pixel jitter: no geometry to find
        if rel is None or rel.inliers.sum() < cfg.min_inliers:
            q.inliers = 0 if rel is None else int(rel.inliers.sum())
            return self._reset(t, q, VoStatus.TOO_FEW_INLIERS)
        inl = rel.inliers
        q.inliers, q.inlier_ratio = int(inl.sum()), float(inl.mean())
        q.parallax_px = float(np.median(rotation_compensated_parallax(pa[inl], pb[inl], self.K, rel.R)))
        if q.parallax_px > 2.0 * q.flow_px + 5.0:
            # removing the estimated rotation made the motion much larger than the flow itself: the rotation is
            # wrong (a degenerate essential matrix from a bad sample). Try plain RANSAC once, else refuse.
            alt = relative_pose(pa, pb, self.K, cfg.backend, cfg.ransac_threshold_px, cfg.ransac_confidence,
                                refine_pose=cfg.refine_pose, method="ransac")
            alt_par = (float(np.median(rotation_compensated_parallax(pa[alt.inliers], pb[alt.inliers], self.K, alt.R)))
                       if alt is not None and alt.inliers.sum() >= cfg.min_inliers else np.inf)
            if alt_par > 2.0 * q.flow_px + 5.0:
                return self._reset(t, q, VoStatus.IMPLAUSIBLE_MOTION)
            rel, inl = alt, alt.inliers
            q.inliers, q.inlier_ratio, q.parallax_px = int(inl.sum()), float(inl.mean()), alt_par
        if q.parallax_px < cfg.min_parallax_px:
            if t - kf.t < cfg.max_keyframe_interval_s:  # wait for more baseline
                q.ms_geometry = 1000 * (time.perf_counter() - t0)
                return q
            status = VoStatus.STANDSTILL if q.flow_px < cfg.standstill_flow_px else VoStatus.PURE_ROTATION
            R_ab = np.eye(3) if status == VoStatus.STANDSTILL else self._homography_rotation(pa, pb, rel.R)
            c0_R_c1 = R_ab.T
            R_new = kf.R @ c0_R_c1
            q.status, q.keyframe = status, True
            self._measure(kf.t, t, c0_R_c1, np.zeros(3), status, q, True, q.inliers, q.parallax_px)
            q.ms_geometry = 1000 * (time.perf_counter() - t0)
            self._new_keyframe(t, R_new, kf.p, q)
            self._add_pose(t, R_new, kf.p)
            return q

        # scale from the landmarks of the previous pair
        ids_in = common[inl]
        c0_R_c1 = rel.R.T
        R_new = kf.R @ c0_R_c1
        d = kf.R @ (-rel.R.T @ rel.t)  # direction of travel in the world, unit
        rays = self._rays(pb[inl], R_new)
        # scale: the step length s that puts the camera centre p_A + s d on the rays towards the landmarks
        # (triangulated over the longest baseline each has), least squares per point, median over points
        ratios, weights = np.zeros(0), np.zeros(0)
        have = [k for k, i in enumerate(ids_in) if int(i) in self.landmarks]
        if have:
            Xl = np.array([self.landmarks[int(ids_in[k])][0] for k in have])
            gamma = np.array([self.landmarks[int(ids_in[k])][1] for k in have])
            b = rays[have]
            cross_db = np.cross(d, b)
            denom = np.einsum("ij,ij->i", cross_db, cross_db)
            well = denom > np.sin(np.radians(cfg.min_triangulation_deg)) ** 2  # not along the motion
            num = np.einsum("ij,ij->i", np.cross(Xl - kf.p, b), cross_db)
            s_i = num[well] / denom[well]
            pos = s_i > 0
            ratios, Xl, gamma = s_i[pos], Xl[well][pos], gamma[well][pos]
            if len(ratios):
                weights = _scale_weights(Xl, gamma, kf.p, kf.p + float(np.median(ratios)) * d)
        q.scale_points = len(ratios)
        if not self.scaled_once:
            s, how = 1.0, VoStatus.OK
        elif len(ratios) >= cfg.min_scale_points:
            s, how = _weighted_median(ratios, weights), VoStatus.OK
        else:
            s, how = self.last_step, VoStatus.SCALE_CARRIED
        q.scale_ratio = s / self.last_step if self.scaled_once else 1.0
        self.scaled_once = True
        self.last_step = s
        c0_t_c1 = s * (-rel.R.T @ rel.t)
        p_new = kf.p + kf.R @ c0_t_c1
        self._update_landmarks(ids_in, p_new, rays)
        q.status, q.keyframe = (VoStatus.OK if how == VoStatus.OK else VoStatus.SCALE_CARRIED), True
        self._measure(kf.t, t, c0_R_c1, c0_t_c1, VoStatus.OK, q, False, q.inliers, q.parallax_px)
        q.ms_geometry = 1000 * (time.perf_counter() - t0)
        self._new_keyframe(t, R_new, p_new, q)
        self._add_pose(t, R_new, p_new)
        return q

    def _standstill(self, t, q: FrameQuality, t0: float, n: int) -> FrameQuality:
        """No flow: the camera is at rest (a keyframe once ``max_keyframe_interval_s`` has passed)."""
        if t - self.kf.t < self.cfg.max_keyframe_interval_s:
            return q
        kf = self.kf
        q.status, q.keyframe = VoStatus.STANDSTILL, True
        self._measure(kf.t, t, np.eye(3), np.zeros(3), VoStatus.STANDSTILL, q, True, n, float("nan"))
        q.ms_geometry = 1000 * (time.perf_counter() - t0)
        self._new_keyframe(t, kf.R, kf.p, q)
        self._add_pose(t, kf.R, kf.p)
        return q

    def _rays(self, px: np.ndarray, world_R_cam: np.ndarray) -> np.ndarray:
        """Unit viewing rays in the world of ideal (undistorted) pixels."""
        h = np.column_stack([px, np.ones(len(px))]) @ np.linalg.inv(self.K).T
        r = h @ world_R_cam.T
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    def _update_landmarks(self, ids: np.ndarray, centre: np.ndarray, rays: np.ndarray) -> None:
        """Each track's landmark: the midpoint of its first keyframe ray and the current one, kept when the
        rays meet at least at ``min_triangulation_deg`` in front of both."""
        first = [k for k, i in enumerate(ids) if int(i) in self.first_obs]
        if first:
            c1 = np.array([self.first_obs[int(ids[k])][0] for k in first])
            r1 = np.array([self.first_obs[int(ids[k])][1] for k in first])
            r2 = rays[first]
            w = centre - c1
            b11, b12, b22 = np.einsum("ij,ij->i", r1, r1), np.einsum("ij,ij->i", r1, r2), np.einsum("ij,ij->i", r2, r2)
            d1, d2 = np.einsum("ij,ij->i", r1, w), np.einsum("ij,ij->i", r2, w)
            det = b11 * b22 - b12**2
            with np.errstate(divide="ignore", invalid="ignore"):
                a1 = (d1 * b22 - b12 * d2) / det
                a2 = (b12 * d1 - b11 * d2) / det
            X = 0.5 * (c1 + a1[:, None] * r1 + centre + a2[:, None] * r2)
            good = (a1 > 0) & (a2 > 0) & (b12 < np.cos(np.radians(self.cfg.min_triangulation_deg))) & np.isfinite(det)
            gamma = np.arccos(np.clip(b12, -1.0, 1.0))
            for k, g, x, a in zip(first, good, X, gamma):
                if g:
                    self.landmarks[int(ids[k])] = (x, float(a))

    def _orb_match(self, a, b):
        ia, ib = self.orb.match(a, b)
        # descriptor matches across the image are repeated texture, not motion: bound the displacement
        d = np.linalg.norm(b[0][ib] - a[0][ia], axis=1) if len(ia) else np.zeros(0)
        keep = d < self.cfg.orb_max_flow_ratio * self.cam.width
        ia, ib = ia[keep], ib[keep]
        return a[0][ia], b[0][ib], ia, ib

    def _homography_rotation(self, pa, pb, fallback: np.ndarray) -> np.ndarray:
        H, _ = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
        if H is None:
            return fallback
        M = np.linalg.inv(self.K) @ H @ self.K
        U, _, Vt = np.linalg.svd(M)
        R = U @ Vt
        return R * np.sign(np.linalg.det(R))

    def _reset(self, t, q: FrameQuality, status: str) -> FrameQuality:
        """Tracking or geometry failed: start again from this frame; the pose is carried (unknown motion)."""
        kf = self.kf
        q.status, q.keyframe = status, True
        self._measure(kf.t, t, np.eye(3), np.zeros(3), status, q, True, q.inliers, float("nan"))
        self.landmarks, self.first_obs = {}, {}  # the pose is carried, so old rays no longer hold
        # (the next step's scale is carried from the last one)
        if self.orb is not None:
            self._orb_ids = np.arange(self._next_orb_id, self._next_orb_id + len(self._orb_cur[0]))
            self._next_orb_id += len(self._orb_cur[0])
        self._new_keyframe(t, kf.R, kf.p, q)
        self._add_pose(t, kf.R, kf.p)
        return q


def _scale_weights(X: np.ndarray, gamma: np.ndarray, c_a: np.ndarray, c_b: np.ndarray) -> np.ndarray:
    """Inverse relative variance of each landmark's step length. A landmark triangulated under the angle
    ``gamma`` has a relative depth error ~ sigma / gamma; the new step subtends ``beta`` at it (from ``c_a`` to
    ``c_b``), which adds ~ sigma / beta. Weight = 1 / (1/gamma^2 + 1/beta^2) (the ray noise sigma cancels)."""
    u, v = X - c_a, X - c_b
    cosb = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    beta = np.arccos(np.clip(cosb, -1.0, 1.0))
    return 1.0 / (1.0 / np.maximum(gamma, 1e-6) ** 2 + 1.0 / np.maximum(beta, 1e-6) ** 2)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    c = np.cumsum(w[order])
    return float(x[order][np.searchsorted(c, 0.5 * c[-1])])
