"""Rerun recordings (``--rerun FILE.rrd`` on ``run``, ``compare`` and ``vo``).

Entities (world in NED, metres; time line ``time`` in seconds of the dataset's master clock):

- ``world/ground_truth`` (path, static) and ``world/ground_truth/position`` (a point over time);
- ``world/<estimate>`` (path, static), ``world/<estimate>/position`` (over time) and
  ``world/<estimate>/sigma3`` (3-sigma ellipsoids from the position covariance, over time);
- ``world/gnss/used``, ``world/gnss/refused`` (fixes, over time);
- ``camera/image`` and ``camera/image/tracks`` (frames with the tracked features) when the VO runs, at most
  ``IMAGE_MAX_WIDTH`` pixels wide and JPEG-compressed (a recording of a drive stays small);
- time series ``plots/<estimate>/error_north_m``, ``sigma3_north_m``, ``nees``; ``plots/gnss/sigma_h_m``;
  ``plots/vo/tracked``, ``plots/vo/inliers``, ``plots/vo/parallax_px``.

Time series go in one ``send_columns`` call each, not one log call per sample; only camera frames are
logged one by one (one image each). The recording carries a blueprint (:func:`blueprint`): the map, the
time series and the camera side by side.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from fusion.errors import FusionError

IMAGE_MAX_WIDTH = 640  # camera frames wider than this are scaled down (the tracks with them)


def blueprint(camera: bool = True):
    """The layout a recording opens with: the NED map on the left; the time series (errors, 3-sigma, NEES,
    GNSS sigma, VO quality) and the camera with its tracks on the right."""
    import rerun.blueprint as rrb

    right = [rrb.TimeSeriesView(origin="plots", name="errors and sensors")]
    if camera:
        right.append(rrb.Spatial2DView(origin="camera", name="camera"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Spatial3DView(origin="world", name="map (NED)"),
                                        rrb.Vertical(*right), column_shares=[3, 2]), collapse_panels=True)


class RerunLogger:
    def __init__(self, path: Path | None, spawn: bool = False, application_id: str = "fusion", camera: bool = True):
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        self.path_out = Path(path) if path is not None else None
        self._tmp = None
        if self.path_out is not None:  # written to a temporary sibling, renamed on close (atomic)
            self.path_out.parent.mkdir(parents=True, exist_ok=True)
            self._tmp = self.path_out.with_name(f".{self.path_out.name}.{os.getpid()}.tmp")
            self.rec.save(str(self._tmp), default_blueprint=blueprint(camera))
        if spawn:
            if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
                raise FusionError("--rerun-spawn: no display for the Rerun viewer here (DISPLAY is not set); "
                                  "write a recording with --rerun FILE.rrd and open it where a display is")
            try:
                self.rec.spawn(default_blueprint=blueprint(camera))
            except Exception as exc:  # no viewer binary or no display
                raise FusionError(f"--rerun-spawn: cannot start the Rerun viewer ({exc}); use --rerun FILE.rrd") from None
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_DOWN, static=True)  # NED: x north, y east, z down

    def _time(self, t) -> list:
        return [self.rr.TimeColumn("time", duration=np.asarray(t, float))]

    def series(self, entity: str, t: np.ndarray, values: np.ndarray) -> None:
        v = np.asarray(values, float)
        keep = np.isfinite(v)
        if keep.any():
            self.rr.send_columns(entity, indexes=self._time(np.asarray(t)[keep]),
                                 columns=self.rr.Scalars.columns(scalars=v[keep]), recording=self.rec)

    def path(self, entity: str, t: np.ndarray, p: np.ndarray, color) -> None:
        rr = self.rr
        self.rec.log(entity, rr.LineStrips3D([np.asarray(p, float)], colors=[color]), static=True)
        rr.send_columns(f"{entity}/position", indexes=self._time(t),
                        columns=rr.Points3D.columns(positions=np.asarray(p, float)), recording=self.rec)

    def ground_truth(self, gt) -> None:
        self.path("world/ground_truth", gt.stamp_s, gt.ned_p_body, (40, 40, 40))

    def trajectory(self, name: str, tr, k: int = 0) -> None:
        palette = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]
        self.path(f"world/{name}", tr.t, tr.p_ned, palette[k % len(palette)])
        if tr.doc_cov is not None:
            c = tr.doc_cov[:, :3, :3]
            sd = np.sqrt(np.clip(np.stack([c[:, 1, 1], c[:, 0, 0], np.full(len(c), 0.0)], 1), 0, None))  # N, E
            ok = np.all(np.isfinite(sd), 1)
            if ok.any():
                self.rr.send_columns(f"world/{name}/sigma3", indexes=self._time(tr.t[ok]),
                                     columns=self.rr.Ellipsoids3D.columns(centers=tr.p_ned[ok], half_sizes=3 * sd[ok]),
                                     recording=self.rec)

    def errors(self, name: str, series: dict) -> None:
        from fusion.core.metrics import nees

        self.series(f"plots/{name}/error_north_m", series["t"], series["err"][:, 0])
        self.series(f"plots/{name}/error_east_m", series["t"], series["err"][:, 1])
        if series["cov"] is not None:
            self.series(f"plots/{name}/sigma3_north_m", series["t"], 3 * np.sqrt(series["cov"][:, 0, 0]))
            self.series(f"plots/{name}/nees", series["t"], nees(series["err"], series["cov"]))

    def gnss(self, g, gated: np.ndarray | None = None) -> None:
        rr = self.rr
        ok = g.reason == ""
        for name, m in (("used", ok), ("refused", ~ok)):
            if m.any():
                rr.send_columns(f"world/gnss/{name}", indexes=self._time(g.t[m]),
                                columns=rr.Points3D.columns(positions=g.ned[m]), recording=self.rec)
        self.series("plots/gnss/sigma_h_m", g.t, g.sigma_h)

    def vo_quality(self, quality) -> None:
        t = np.array([q.t for q in quality])
        self.series("plots/vo/tracked", t, [q.tracked for q in quality])
        kf = [q for q in quality if q.keyframe]
        tk = np.array([q.t for q in kf])
        self.series("plots/vo/inliers", tk, [q.inliers for q in kf])
        self.series("plots/vo/parallax_px", tk, [q.parallax_px for q in kf])

    def frame(self, t: float, image: np.ndarray | None, tracks: np.ndarray | None) -> None:
        rr = self.rr
        if image is None:
            return
        self.rec.set_time("time", duration=float(t))
        scale = min(1.0, IMAGE_MAX_WIDTH / image.shape[1])
        if scale < 1.0:
            import cv2

            image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        self.rec.log("camera/image", rr.Image(image).compress(jpeg_quality=80))
        if tracks is not None and len(tracks):
            self.rec.log("camera/image/tracks", rr.Points2D(np.asarray(tracks, float) * scale, radii=2.0,
                                                            colors=[(0, 255, 0)]))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None:
            os.replace(self._tmp, self.path_out)

    def abort(self) -> None:
        self.rec.disconnect()
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close() if exc_type is None else self.abort()


def vo_frame_logger(logger: RerunLogger):
    """An ``on_frame`` callback for :func:`fusion.tools.vo_run.run_vo`."""

    def on_frame(i, image, quality, vo):
        tracks = vo.klt.tracks.pts if getattr(vo, "klt", None) is not None else None
        logger.frame(quality.t, image, tracks)

    return on_frame


def count_rows(path: Path) -> dict[str, int]:
    """Rows per entity of a recording, read back with Rerun's own reader."""
    from collections import Counter

    from rerun.chunk import RrdReader

    c: Counter = Counter()
    for chunk in RrdReader(str(path)).stream():
        c[chunk.entity_path] += chunk.num_rows
    return dict(c)
