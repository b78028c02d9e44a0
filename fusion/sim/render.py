"""Camera image renderer: textured planar quads seen through a distorted pinhole camera (no IO).

Inverse mapping, one ray per pixel centre. The undistorted ray of every distorted pixel is computed once per
camera (``cv2.undistortPoints`` iterated to 1e-12, so the forward model is exactly OpenCV's
``projectPoints`` with k1, k2, p1, p2[, k3]). Per frame, each quad that can be visible is intersected with the
rays of the pixel window that can see it; the nearest hit wins (a depth test). The texture is then sampled at
the hit point with trilinear mip-mapping: the mip level follows the pixel footprint on the surface, so far
and grazing surfaces are filtered instead of aliased. Sky pixels get a plain background.

Camera frame: OpenCV optical (x right, y down, z forward). World: NED. Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from calibration.camera_model import CameraModel


@dataclass(frozen=True)
class Texture:
    """A grey texture with its mip pyramid; ``texel_m`` is the size of a level-0 texel.

    For speed the levels are resampled to the level-0 grid (exactly: level-l texel ``i`` sits on level-0
    texel ``2^l i``, cv2.pyrDown's convention) and packed four to an image as channels, so one ``cv2.remap``
    returns four levels at once."""

    stacks: tuple[np.ndarray, ...]  # (H, W, 4) uint8: levels 4j .. 4j+3
    n_levels: int
    texel_m: float
    wrap: bool = True  # repeat outside the image (else: border value)
    border: float = 255.0

    @staticmethod
    def from_image(image: np.ndarray, texel_m: float, wrap: bool = True, border: float = 255.0) -> "Texture":
        levels = [np.asarray(image, np.float32)]
        while min(levels[-1].shape) > 8:
            if wrap:  # OpenCV filters have no wrap border: pad periodically, filter, crop
                padded = np.pad(levels[-1], 4, mode="wrap")
                levels.append(cv2.pyrDown(padded)[2:-2, 2:-2])
            else:
                levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REPLICATE))
        h, w = levels[0].shape
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        mode = cv2.BORDER_WRAP if wrap else cv2.BORDER_REPLICATE
        full = [cv2.remap(lv, xx / 2.0**k, yy / 2.0**k, cv2.INTER_LINEAR, borderMode=mode)
                for k, lv in enumerate(levels)]
        full += [full[-1]] * (-len(full) % 4)
        # uint8: OpenCV's remap is faster on 8-bit images (costs a 0.5 grey-level rounding)
        stacks = tuple(np.clip(np.rint(np.dstack(full[j:j + 4])), 0, 255).astype(np.uint8)
                       for j in range(0, len(full), 4))
        return Texture(stacks, len(levels), float(texel_m), wrap, border)


def noise_texture(rng: np.random.Generator, size: int = 1024, texel_m: float = 0.04) -> Texture:
    """Blocky multi-scale noise: sums of random grey squares 8 to 64 texels wide (rich in corners)."""
    img = np.zeros((size, size), np.float32)
    for block, weight in ((64, 0.35), (32, 0.3), (16, 0.2), (8, 0.15)):
        n = size // block
        grid = rng.uniform(0.0, 1.0, (n, n)).astype(np.float32)
        img += weight * cv2.resize(grid, (size, size), interpolation=cv2.INTER_NEAREST)
    img = cv2.GaussianBlur(np.pad(img, 4, mode="wrap"), (0, 0), 0.6)[4:-4, 4:-4]
    lo, hi = np.percentile(img, [1, 99])
    return Texture.from_image(np.clip(25 + 205 * (img - lo) / (hi - lo), 0, 255), texel_m)


def checker_texture(squares_x: int, squares_y: int, square_m: float, px_per_square: int = 32,
                    margin_squares: float = 1.0) -> Texture:
    """A chessboard of ``squares_x`` x ``squares_y`` squares with a white margin; texture origin = outer corner
    of the margin. Inner corner (i, j) lies at ``((margin + 1 + i) * square_m, (margin + 1 + j) * square_m)``."""
    m = int(round(margin_squares * px_per_square))
    w, h = squares_x * px_per_square + 2 * m, squares_y * px_per_square + 2 * m
    img = np.full((h, w), 255.0, np.float32)
    yy, xx = np.mgrid[0:squares_y * px_per_square, 0:squares_x * px_per_square]
    board = ((xx // px_per_square + yy // px_per_square) % 2 == 0)
    img[m:m + board.shape[0], m:m + board.shape[1]] = np.where(board, 20.0, 235.0)
    return Texture.from_image(img, square_m / px_per_square, wrap=False, border=255.0)


@dataclass(frozen=True)
class Quad:
    """A rectangle ``origin + a * ex + b * ey``, ``0 <= a <= size[0]``, ``0 <= b <= size[1]`` (world frame).

    Texture coordinates are ``(a + tex_offset[0], b + tex_offset[1]) / texel_m`` in texels."""

    origin: np.ndarray
    ex: np.ndarray
    ey: np.ndarray
    size: tuple[float, float]
    texture: int = 0
    tex_offset: tuple[float, float] = (0.0, 0.0)

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.ex, self.ey)

    @cached_property
    def axes(self) -> np.ndarray:
        """Rows: normal, ex, ey."""
        return np.stack([self.normal, self.ex, self.ey])

    def corners(self) -> np.ndarray:
        a, b = self.size
        return np.array([self.origin, self.origin + a * self.ex, self.origin + a * self.ex + b * self.ey,
                         self.origin + b * self.ey])


@dataclass
class Renderer:
    camera: CameraModel
    textures: list[Texture]
    background: float = 200.0
    fog_m: float = 0.0  # > 0: blend towards the background with exp(-distance / fog_m)
    near_m: float = 0.1
    _x: np.ndarray = field(init=False, repr=False)
    _y: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        w, h = self.camera.width, self.camera.height
        uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.camera.K, self.camera.dist, None, None, None, crit)
        xy = xy.reshape(h, w, 2)
        # rays (x, y, 1) in the optical frame: the ray parameter t is the depth
        self._x, self._y = xy[:, :, 0].astype(np.float32), xy[:, :, 1].astype(np.float32)
        self._ray_norm = np.sqrt(1.0 + self._x**2 + self._y**2)
        # conservative pixel windows: the range of undistorted x over each column, y over each row
        self._col_x = (xy[:, :, 0].min(0), xy[:, :, 0].max(0))
        self._row_y = (xy[:, :, 1].min(1), xy[:, :, 1].max(1))

    def _window(self, cam_pts: np.ndarray) -> tuple[slice, slice] | None:
        """Pixel rows/cols that can see the convex polygon ``cam_pts`` (camera frame), or None."""
        z = cam_pts[:, 2]
        if np.all(z <= self.near_m):
            return None
        pts = [p for p in cam_pts if p[2] > self.near_m]
        n = len(cam_pts)
        for i in range(n):  # clip edges at the near plane
            p, q = cam_pts[i], cam_pts[(i + 1) % n]
            if (p[2] - self.near_m) * (q[2] - self.near_m) < 0:
                s = (self.near_m - p[2]) / (q[2] - p[2])
                pts.append(p + s * (q - p))
        pts = np.array(pts)
        x, y = pts[:, 0] / pts[:, 2], pts[:, 1] / pts[:, 2]
        cols = np.nonzero((self._col_x[1] >= x.min()) & (self._col_x[0] <= x.max()))[0]
        rows = np.nonzero((self._row_y[1] >= y.min()) & (self._row_y[0] <= y.max()))[0]
        if not len(cols) or not len(rows):
            return None
        return slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)

    def render(self, world_R_cam: np.ndarray, world_p_cam: np.ndarray, quads: list[Quad]) -> np.ndarray:
        """Float32 grey image (H, W) of ``quads`` seen from the camera pose (camera-to-world)."""
        h, w = self.camera.height, self.camera.width
        R = np.asarray(world_R_cam, np.float64)
        p = np.asarray(world_p_cam, np.float64)
        f = 0.5 * (self.camera.fx + self.camera.fy)
        depth = np.full((h, w), np.inf, np.float32)
        tex_of = np.full((h, w), -1, np.int32)
        tu = np.zeros((h, w), np.float32)  # texel coordinates (level 0) and mip level of the visible surface
        tv = np.zeros((h, w), np.float32)
        level = np.zeros((h, w), np.float32)
        cams = [(q.corners() - p) @ R for q in quads]
        order = np.argsort([np.linalg.norm(c, axis=1).min() for c in cams])  # near first: occlusion culling
        for k in order:
            q, cam_pts = quads[k], cams[k]
            win = self._window(cam_pts)
            if win is None:
                continue
            dv = depth[win]
            if dv.max() < max(cam_pts[:, 2].min(), self.near_m):  # hidden behind nearer surfaces
                continue
            tex = self.textures[q.texture]
            # plane axes in camera coordinates; a ray (x, y, 1) hits at depth t = -n.d / n.r (d = camera - origin),
            # at plane coordinates a = ex.d + t ex.r, b = ey.d + t ey.r
            A64 = q.axes @ R  # rows: n, ex, ey in camera axes
            A = A64.astype(np.float32)
            off = A64 @ (R.T @ (p - q.origin))
            x, y = self._x[win], self._y[win]
            rn = x * A[0, 0] + y * A[0, 1] + A[0, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(-off[0]) / rn
            a = np.float32(off[1]) + t * (x * A[1, 0] + y * A[1, 1] + A[1, 2])
            b = np.float32(off[2]) + t * (x * A[2, 0] + y * A[2, 1] + A[2, 2])
            hit = (t > self.near_m) & (t < dv) & (a >= 0) & (a <= q.size[0]) & (b >= 0) & (b <= q.size[1])
            if not hit.any():
                continue
            inv = np.float32(1.0 / tex.texel_m)
            np.copyto(dv, t, where=hit)
            np.copyto(tex_of[win], q.texture, where=hit)
            # texel centres at integer coordinates: surface coordinate 0 is the outer edge of texel 0
            np.copyto(tu[win], (a + np.float32(q.tex_offset[0])) * inv - np.float32(0.5), where=hit)
            np.copyto(tv[win], (b + np.float32(q.tex_offset[1])) * inv - np.float32(0.5), where=hit)
            # footprint of one pixel on the surface [texels]: distance / f over the incidence cosine, the
            # obliqueness counted half (sqrt) so grazing ground keeps its detail along the view direction
            rnorm = self._ray_norm[win]
            cos_i = np.maximum(np.abs(rn) / rnorm, np.float32(0.05))
            foot = t * rnorm * inv / (np.float32(f) * np.sqrt(cos_i))
            np.copyto(level[win], np.log2(np.maximum(foot, np.float32(1e-6))), where=hit)
        out = np.full((h, w), self.background, np.float32)
        flat = out.reshape(-1)
        for tex_id in sorted({q.texture for q in quads}):
            idx = np.flatnonzero(tex_of == tex_id)
            if len(idx):
                flat[idx] = _sample_trilinear(self.textures[tex_id], tu.reshape(-1)[idx], tv.reshape(-1)[idx],
                                              level.reshape(-1)[idx])
        if self.fog_m > 0:
            fog = np.exp(-depth * self._ray_norm / np.float32(self.fog_m))  # 0 where nothing was hit
            out = np.float32(self.background) + fog * (out - np.float32(self.background))
        return out


_MAP_COLS = 4096


def _sample_trilinear(tex: Texture, u: np.ndarray, v: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Bilinear samples at level-0 texel coordinates ``(u, v)`` (texel centres at integers), blended linearly
    between the two mip levels around ``level``."""
    level = np.clip(level, 0.0, tex.n_levels - 1).astype(np.float32)
    out = np.zeros(u.shape, np.float32)
    border = cv2.BORDER_WRAP if tex.wrap else cv2.BORDER_CONSTANT
    for j, img in enumerate(tex.stacks):
        first = 4 * j
        sel = (level > first - 1) & (level < first + 4)  # pixels with a weight in this stack's levels
        if not sel.any():
            continue
        idx = None if sel.all() else np.flatnonzero(sel)
        uu, vv, ll = (u, v, level) if idx is None else (u[idx], v[idx], level[idx])
        n = len(uu)
        pad = -n % _MAP_COLS  # remap maps must be narrower than 32767: fold the list into rows
        mu, mv = (np.pad(x, (0, pad)).reshape(-1, _MAP_COLS) for x in (uu, vv))
        # BORDER_WRAP repeats any number of periods (coordinates must stay below 32767)
        val = cv2.remap(img, mu, mv, cv2.INTER_LINEAR, borderMode=border,
                        borderValue=(tex.border,) * 4).reshape(-1, 4)[:n]
        wgt = np.maximum(np.float32(1.0) - np.abs(ll[:, None] - np.arange(first, first + 4, dtype=np.float32)), 0)
        contrib = np.einsum("ij,ij->i", val.astype(np.float32), wgt)
        if idx is None:
            out += contrib
        else:
            out[idx] += contrib
    return out
