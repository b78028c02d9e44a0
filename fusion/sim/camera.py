"""Simulated camera: the textured world along the route, camera poses, rendered frames, chessboard captures.

No file IO here: frames are returned as arrays and written by :mod:`fusion.sim.simulate`.
World: a ground plane ``ground_below_m`` below the lowest body position (textured with world-fixed noise)
and vertical building facades on both sides of the route (one texture, a random offset each), placed every
``facade_spacing_m`` along the route extended 100 m before the start and after the end, and removed where
they would come closer than ``min_clearance_m`` to the route (corners).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from calibration.camera_model import CameraModel
from fusion.core.frames import FRD_R_CAMOPT, euler_zyx_to_rot, quat_wxyz_to_rot, rot_to_quat_wxyz, slerp_wxyz
from fusion.sim.config import CameraSimConfig, ChessboardCaptureConfig, FaultKind, ScenarioConfig
from fusion.sim.motion import Motion
from fusion.sim.render import Quad, Renderer, checker_texture, noise_texture

GROUND_HALF_M = 250.0  # half size of the ground quad around the camera
CULL_M = 130.0  # facades farther than this from the camera are not drawn (fog leaves them 40 % contrast)


def camera_model(cfg: CameraSimConfig) -> CameraModel:
    K = np.array([[cfg.fx, 0.0, cfg.cx], [0.0, cfg.fy, cfg.cy], [0.0, 0.0, 1.0]])
    return CameraModel(K, np.asarray(cfg.distortion, float), cfg.width, cfg.height)


def body_T_cam(cfg: CameraSimConfig) -> tuple[np.ndarray, np.ndarray]:
    """``body_R_cam`` (optical axes) and the camera centre in the body frame."""
    y, p, r = np.radians(cfg.mount_ypr_deg)
    return euler_zyx_to_rot(y, p, r) @ FRD_R_CAMOPT, np.asarray(cfg.position_m, float)


@dataclass(frozen=True)
class CameraPoses:
    t: np.ndarray  # (N,) seconds from the scenario start
    world_R_cam: np.ndarray  # (N, 3, 3)
    world_p_cam: np.ndarray  # (N, 3)


def camera_poses(motion: Motion, cfg: CameraSimConfig) -> CameraPoses:
    """True camera poses at the frame times ``k / rate`` (body pose interpolated: position linearly,
    attitude by slerp, between the IMU-rate truth samples)."""
    t = np.arange(int(np.floor(motion.t[-1] * cfg.rate_hz + 1e-9)) + 1) / cfg.rate_hz
    p = np.column_stack([np.interp(t, motion.t, motion.position[:, k]) for k in range(3)])
    R = quat_wxyz_to_rot(slerp_wxyz(t, motion.t, rot_to_quat_wxyz(motion.ned_R_body)))
    b_R_c, b_p_c = body_T_cam(cfg)
    return CameraPoses(t, R @ b_R_c, p + R @ b_p_c)


@dataclass
class World:
    renderer: Renderer
    facades: list[Quad]
    centres: np.ndarray  # (M, 3) facade centres, for culling
    ground_d: float

    def quads_near(self, p: np.ndarray, forward: np.ndarray | None = None) -> list[Quad]:
        # the ground quad's corner snaps to the texture period: world-fixed texture, small texel coordinates
        period = self.renderer.textures[0].stacks[0].shape[0] * self.renderer.textures[0].texel_m
        n0, e0 = (np.floor((p[:2] - GROUND_HALF_M) / period) * period)
        ground = Quad(np.array([n0, e0, self.ground_d]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                      (2 * GROUND_HALF_M + period, 2 * GROUND_HALF_M + period), 0)
        if not len(self.facades):
            return [ground]
        rel = self.centres[:, :2] - p[:2]
        keep = np.linalg.norm(rel, axis=1) < CULL_M
        if forward is not None:  # facades are at most ~20 m long: one whose centre is 15 m behind is not seen
            keep &= rel @ forward[:2] > -15.0
        near = np.nonzero(keep)[0]
        return [ground] + [self.facades[i] for i in near]

    def render(self, R: np.ndarray, p: np.ndarray) -> np.ndarray:
        return self.renderer.render(R, p, self.quads_near(p, R[:, 2]))


def build_world(motion: Motion, cfg: CameraSimConfig, rng: np.random.Generator) -> World:
    cam = camera_model(cfg)
    textures = [noise_texture(rng, 1024, cfg.texel_m), noise_texture(rng, 1024, cfg.texel_m)]
    ground_d = float(motion.position[:, 2].max() + cfg.ground_below_m)
    # the route, resampled every metre, extended straight 100 m before the start and after the end
    pos = motion.position[:, :2]
    yaw0, yaw1 = motion.euler[0, 0], motion.euler[-1, 0]
    head = lambda y: np.array([np.cos(y), np.sin(y)])  # noqa: E731
    ext = np.arange(1.0, 101.0)[:, None]
    route = np.vstack([pos[0] - ext[::-1] * head(yaw0), pos, pos[-1] + ext * head(yaw1)])
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-9])
    s, route = s[keep], route[keep]
    tree = cKDTree(route)
    facades, centres = [], []
    for s0 in np.arange(0.0, s[-1], cfg.facade_spacing_m):
        c = np.array([np.interp(s0, s, route[:, 0]), np.interp(s0, s, route[:, 1])])
        c2 = np.array([np.interp(s0 + 1.0, s, route[:, 0]), np.interp(s0 + 1.0, s, route[:, 1])])
        tangent = c2 - c
        if np.linalg.norm(tangent) < 1e-6:
            continue
        tangent /= np.linalg.norm(tangent)
        left = np.array([-tangent[1], tangent[0]])
        for side in (-1.0, 1.0):
            length = cfg.facade_spacing_m * rng.uniform(0.6, 0.95)
            off = rng.uniform(*cfg.facade_offset_m)
            height = rng.uniform(*cfg.facade_height_m)
            start = c + side * off * left - 0.5 * length * tangent
            samples = start + np.linspace(0, length, 8)[:, None] * tangent
            if tree.query(samples)[0].min() < cfg.min_clearance_m:
                continue
            origin = np.array([start[0], start[1], ground_d])
            q = Quad(origin, np.array([tangent[0], tangent[1], 0.0]), np.array([0.0, 0.0, -1.0]), (length, height),
                     1, tuple(rng.uniform(0, 40.0, 2)))
            facades.append(q)
            centres.append(origin + 0.5 * length * q.ex + 0.5 * height * q.ey)
    renderer = Renderer(cam, textures, background=205.0, fog_m=cfg.fog_m)
    return World(renderer, facades, np.array(centres).reshape(-1, 3), ground_d)


class ImageNoise:
    """Additive white Gaussian noise, fast: each frame takes a random window of a bank of normal samples four
    frames long (frames are independent in distribution; a sample value recurs at most a few times across
    the whole sequence, at other pixels)."""

    def __init__(self, shape: tuple[int, ...], sigma: float, rng: np.random.Generator):
        self.shape, self.rng, self.n = shape, rng, int(np.prod(shape))
        self.bank = np.float32(sigma) * rng.standard_normal(4 * self.n, dtype=np.float32) if sigma > 0 else None

    def __call__(self, img: np.ndarray) -> np.ndarray:
        """uint8 image: ``img`` plus noise, rounded and saturated."""
        if self.bank is None:
            return cv2.add(img, 0.0, dtype=cv2.CV_8U)
        k = int(self.rng.integers(0, 3 * self.n))
        return cv2.add(img, self.bank[k:k + self.n].reshape(self.shape), dtype=cv2.CV_8U)


def render_frames(motion: Motion, scen: ScenarioConfig, poses: CameraPoses,
                  rng: np.random.Generator) -> Iterator[np.ndarray]:
    """The frames (uint8, grey or BGR) in order, with image noise and the camera faults applied."""
    cfg = scen.camera
    world = build_world(motion, cfg, rng)
    faults = [f for f in scen.faults if f.kind in (FaultKind.CAMERA_BLANK, FaultKind.CAMERA_BLUR)]
    noise = ImageNoise((cfg.height, cfg.width), cfg.noise_sigma, rng)
    for i, t in enumerate(poses.t):
        img = world.render(poses.world_R_cam[i], poses.world_p_cam[i])
        for f in faults:
            if f.t0_s <= t < f.t1_s:
                if f.kind == FaultKind.CAMERA_BLANK:
                    img = np.zeros_like(img)
                else:
                    img = cv2.GaussianBlur(img, (0, 0), f.blur_sigma_px)
        out = noise(img)
        if cfg.color:  # a uniform warm tint on the grey scene, BGR order
            out = np.clip(out[..., None] * np.array([0.85, 0.97, 1.08]), 0, 255).astype(np.uint8)
        yield out


# --------------------------------------------------------------------------------- calibration captures
@dataclass(frozen=True)
class ChessboardView:
    image: np.ndarray  # uint8 grey
    cam_R_board: np.ndarray
    cam_t_board: np.ndarray
    corners_px: np.ndarray  # (rows * cols, 2) true projections of the inner corners, OpenCV order


def board_points(cfg: ChessboardCaptureConfig) -> np.ndarray:
    """Inner corners in the board frame (z = 0), in ``findChessboardCorners``' row-major order [m]."""
    cols, rows = cfg.inner_corners
    g = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * cfg.square_m
    return np.column_stack([g, np.zeros(len(g))])


def render_chessboards(cam_cfg: CameraSimConfig, cfg: ChessboardCaptureConfig,
                       rng: np.random.Generator, noise_sigma: float | None = None) -> list[ChessboardView]:
    """Views of a chessboard in front of the camera: random distance, tilt and position that keep the whole
    board inside the image. The board frame's origin is the first inner corner."""
    cam = camera_model(cam_cfg)
    cols, rows = cfg.inner_corners
    margin = 1.0
    tex = checker_texture(cols + 1, rows + 1, cfg.square_m, px_per_square=48, margin_squares=margin)
    renderer = Renderer(cam, [tex], background=120.0)
    # board quad in the board frame: the texture origin is the outer margin corner
    o = -(margin + 1.0) * cfg.square_m
    size = ((cols + 1 + 2 * margin) * cfg.square_m, (rows + 1 + 2 * margin) * cfg.square_m)
    obj = board_points(cfg)
    noise = ImageNoise((cam.height, cam.width), cam_cfg.noise_sigma if noise_sigma is None else noise_sigma, rng)
    views = []
    while len(views) < cfg.views:
        ax, ay = np.radians(rng.uniform(-cfg.max_tilt_deg, cfg.max_tilt_deg, 2))
        az = np.radians(rng.uniform(-20, 20))
        c_R_b = euler_zyx_to_rot(az, ay, ax)
        dist = rng.uniform(*cfg.distance_m)
        centre_b = np.array([(cols - 1) / 2 * cfg.square_m, (rows - 1) / 2 * cfg.square_m, 0.0])
        shift = rng.uniform(-0.3, 0.3, 2) * dist
        c_t_b = np.array([shift[0], shift[1], dist]) - c_R_b @ centre_b
        outline = np.array([[o, o, 0], [o + size[0], o, 0], [o + size[0], o + size[1], 0], [o, o + size[1], 0]])
        px, _ = cv2.projectPoints(outline, cv2.Rodrigues(c_R_b)[0], c_t_b, cam.K, cam.dist)
        px = px.reshape(-1, 2)
        if (c_R_b @ outline.T + c_t_b[:, None])[2].min() < 0.05 or px.min() < 5 or \
                px[:, 0].max() > cam.width - 6 or px[:, 1].max() > cam.height - 6:
            continue
        # the quad in the "world" = board frame; camera pose = inverse of the board pose in the camera
        quad = Quad(np.array([o, o, 0.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), size, 0)
        img = renderer.render(c_R_b.T, -c_R_b.T @ c_t_b, [quad])
        corners, _ = cv2.projectPoints(obj, cv2.Rodrigues(c_R_b)[0], c_t_b, cam.K, cam.dist)
        views.append(ChessboardView(noise(img), c_R_b, c_t_b, corners.reshape(-1, 2)))
    return views
