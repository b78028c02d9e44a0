"""Configuration of the monocular VO (the ``vo`` section of the fusion config)."""

from __future__ import annotations

from enum import StrEnum

from pydantic import BaseModel, ConfigDict, Field


class Detector(StrEnum):
    GFTT = "gftt"
    FAST = "fast"


class Matcher(StrEnum):
    KLT = "klt"
    ORB = "orb"


class Backend(StrEnum):
    OPENCV = "opencv"
    PYCOLMAP = "pycolmap"


class VoConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    matcher: Matcher = Field(Matcher.KLT, description="klt: corners tracked frame to frame (fast); orb: ORB "
                             "descriptors matched keyframe to frame (large motions)")
    backend: Backend = Field(Backend.OPENCV, description="relative pose: OpenCV findEssentialMat + recoverPose, "
                             "or pycolmap estimate_essential_matrix (LO-RANSAC)")
    detector: Detector = Field(Detector.GFTT, description="corner detector for KLT")
    max_features: int = Field(300, ge=20, le=20000, description="bound on tracked features (speed depends on it)")
    grid: tuple[int, int] = Field((8, 4), description="detection buckets (columns, rows); each gets max_features / cells")
    min_distance_px: float = Field(10.0, gt=0, description="minimum spacing of detected corners [px]")
    gftt_quality: float = Field(0.005, gt=0, lt=1, description="GFTT quality level (fraction of the best corner)")
    fast_threshold: int = Field(20, ge=1, le=255, description="FAST intensity threshold")
    redetect_ratio: float = Field(0.7, gt=0, le=1, description="re-detect when tracks fall below this x max_features")
    klt_window: int = Field(21, ge=5, le=61, description="KLT window size [px]")
    klt_levels: int = Field(3, ge=0, le=6, description="KLT pyramid levels above the image")
    fb_threshold_px: float = Field(1.0, gt=0, description="forward-backward KLT check [px]")
    klt_iterations: int = Field(20, ge=1, le=100, description="KLT iterations per pyramid level")
    klt_epsilon: float = Field(0.03, gt=0, description="KLT convergence threshold [px]")
    orb_features: int = Field(2000, ge=100, description="ORB features per image (matcher orb)")
    orb_max_flow_ratio: float = Field(0.15, gt=0, le=1, description="ORB matches moving more than this fraction of "
                                      "the image width are refused (repeated texture)")
    ransac_threshold_px: float = Field(1.0, gt=0, description="epipolar RANSAC threshold [px]")
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    refine_pose: bool = Field(False, description="least-squares refinement of the pose on the RANSAC inliers "
                              "(pycolmap refine_relative_pose, Sampson error)")
    min_inliers: int = Field(30, ge=8, description="fewer inliers: status too_few_inliers")
    min_tracked: int = Field(40, ge=8, description="fewer tracks: status too_few_tracks")
    keyframe_parallax_px: float = Field(10.0, gt=0, description="new keyframe when the median flow since the last "
                                        "one exceeds this [px]")
    keyframe_min_tracked_ratio: float = Field(0.6, gt=0, le=1, description="... or when fewer than this fraction "
                                              "of the keyframe's tracks survive")
    max_keyframe_interval_s: float = Field(1.0, gt=0, description="... or after this long (standstill, pure rotation)")
    min_parallax_px: float = Field(2.0, gt=0, description="rotation-compensated median parallax under which the "
                                   "translation direction is not observable (standstill or pure rotation) [px]")
    standstill_flow_px: float = Field(0.5, gt=0, description="median raw flow under which the camera is at rest [px]")
    min_triangulation_deg: float = Field(2.0, gt=0, description="points seen under less parallax are not "
                                         "used as landmarks for the scale [deg]")
    min_scale_points: int = Field(10, ge=3, description="fewer common landmarks: the scale is carried from the last "
                                  "step (flagged scale_carried)")
    pixel_sigma_px: float = Field(0.7, gt=0, description="feature noise for the covariance estimate [px]")
    normalize_images: bool = Field(True, description="normalise each image's mean and contrast before tracking "
                                   "(robust to exposure changes)")
