"""Feature front end: bucketed corner detection and pyramidal KLT tracking with a forward-backward check;
ORB matching as the alternative for large motions. Works on (distorted) image pixels; the geometry
undistorts the point coordinates, not the images (cheaper, and no resampling of the image noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vo.config import Detector, VoConfig


@dataclass
class Tracks:
    """Current features: pixel positions (N, 2) float32 and persistent ids (N,)."""

    pts: np.ndarray
    ids: np.ndarray

    @staticmethod
    def empty() -> "Tracks":
        return Tracks(np.zeros((0, 2), np.float32), np.zeros(0, np.int64))

    def __len__(self) -> int:
        return len(self.ids)


def normalize(img: np.ndarray) -> np.ndarray:
    """Global gain/offset normalisation to mean 128, std 48 (KLT assumes constant brightness)."""
    m, s = cv2.meanStdDev(img)
    s = max(float(s[0, 0]), 1.0)
    return cv2.convertScaleAbs(img, alpha=48.0 / s, beta=128.0 - 48.0 * float(m[0, 0]) / s)


class KltTracker:
    def __init__(self, cfg: VoConfig, shape: tuple[int, int]):
        self.cfg = cfg
        self.shape = shape  # (h, w)
        self.next_id = 0
        self._prev_pyr = None
        self.tracks = Tracks.empty()
        w = cfg.klt_window
        self._lk = dict(winSize=(w, w), maxLevel=cfg.klt_levels,
                        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, self.cfg.klt_iterations, self.cfg.klt_epsilon))
        if cfg.detector == Detector.FAST:
            self._fast = cv2.FastFeatureDetector_create(cfg.fast_threshold, nonmaxSuppression=True)

    def track(self, img: np.ndarray) -> Tracks:
        """Track the current features into ``img`` (forward, then backward for the check)."""
        # (the Python binding takes images, not prebuilt pyramids: OpenCV builds them inside each call)
        pyr = img
        if self._prev_pyr is not None and len(self.tracks):
            p0 = self.tracks.pts.reshape(-1, 1, 2)
            p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._prev_pyr, pyr, p0, None, **self._lk)
            p0b, st2, _ = cv2.calcOpticalFlowPyrLK(pyr, self._prev_pyr, p1, None, **self._lk)
            fb = np.linalg.norm((p0 - p0b).reshape(-1, 2), axis=1)
            h, w = self.shape
            p1 = p1.reshape(-1, 2)
            ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < self.cfg.fb_threshold_px) & \
                 (p1[:, 0] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= h - 1)
            self.tracks = Tracks(p1[ok].astype(np.float32), self.tracks.ids[ok])
        else:
            self.tracks = Tracks.empty()
        self._prev_pyr = pyr
        self._img = img
        return self.tracks

    def replenish(self) -> int:
        """Detect new corners in the buckets that lack them, up to ``max_features``; returns how many."""
        cfg = self.cfg
        if len(self.tracks) >= cfg.redetect_ratio * cfg.max_features:
            return 0
        h, w = self.shape
        cols, rows = cfg.grid
        per_cell = max(1, cfg.max_features // (cols * rows))
        mask = np.full((h, w), 255, np.uint8)
        for x, y in self.tracks.pts:
            cv2.circle(mask, (int(x), int(y)), int(cfg.min_distance_px), 0, -1)
        counts = np.zeros((rows, cols), int)
        if len(self.tracks):
            cx = np.clip((self.tracks.pts[:, 0] * cols / w).astype(int), 0, cols - 1)
            cy = np.clip((self.tracks.pts[:, 1] * rows / h).astype(int), 0, rows - 1)
            np.add.at(counts, (cy, cx), 1)
        new = []
        for r in range(rows):
            for c in range(cols):
                need = per_cell - counts[r, c]
                if need <= 0:
                    continue
                y0, y1 = r * h // rows, (r + 1) * h // rows
                x0, x1 = c * w // cols, (c + 1) * w // cols
                sub = self._img[y0:y1, x0:x1]
                m = mask[y0:y1, x0:x1]
                if cfg.detector == Detector.GFTT:
                    pts = cv2.goodFeaturesToTrack(sub, need, cfg.gftt_quality, cfg.min_distance_px, mask=m,
                                                  blockSize=5)
                    pts = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)
                else:
                    kps = sorted(self._fast.detect(sub, m), key=lambda k: -k.response)[:need]
                    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
                if len(pts):
                    new.append(pts + np.array([x0, y0], np.float32))
        if not new:
            return 0
        pts = np.vstack(new).astype(np.float32)
        ids = np.arange(self.next_id, self.next_id + len(pts))
        self.next_id += len(pts)
        self.tracks = Tracks(np.vstack([self.tracks.pts, pts]), np.concatenate([self.tracks.ids, ids]))
        return len(pts)


class OrbMatcher:
    """ORB keypoints + descriptors; matches keyframe to frame (Hamming, mutual best, Lowe ratio 0.8)."""

    def __init__(self, cfg: VoConfig):
        self.orb = cv2.ORB_create(cfg.orb_features, fastThreshold=cfg.fast_threshold)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def features(self, img: np.ndarray):
        kps, desc = self.orb.detectAndCompute(img, None)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        if len(pts):  # ORB positions are quantised by the pyramid level: refine to sub-pixel corners
            pts = cv2.cornerSubPix(img, pts.reshape(-1, 1, 2), (4, 4), (-1, -1),
                                   (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03)).reshape(-1, 2)
        return pts, desc

    def match(self, a, b) -> tuple[np.ndarray, np.ndarray]:
        """Indices ``(ia, ib)`` of the matched features of ``a`` and ``b`` (each ``(points, descriptors)``)."""
        (_, da), (_, db) = a, b
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        knn = self.bf.knnMatch(da, db, k=2)
        back = {m[0].queryIdx: m[0].trainIdx for m in self.bf.knnMatch(db, da, k=1) if m}
        ia, ib = [], []
        for pair in knn:
            if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance and back.get(pair[0].trainIdx) == pair[0].queryIdx:
                ia.append(pair[0].queryIdx)
                ib.append(pair[0].trainIdx)
        return np.array(ia, int), np.array(ib, int)
