"""Rerun recordings (``--rerun FILE.rrd`` on ``run``, ``compare`` and ``vo``).

Entities (world in NED, metres; time line ``time`` in seconds of the dataset's master clock):

- ``world/ground_truth`` (path, static) and ``world/ground_truth/position`` (a point over time);
- ``world/<estimate>`` (path, static), ``world/<estimate>/position`` (over time) and
  ``world/<estimate>/sigma3`` (3-sigma ellipsoids from the position covariance, over time);
- ``world/gnss/used``, ``world/gnss/refused`` (fixes, over time);
- ``camera/image`` (JPEG-compressed, scaled by ``image_scale``: 1/4 by default, ``--rerun-image-scale``, and
  at most ``IMAGE_MAX_WIDTH`` pixels wide), ``camera/image/keypoints`` (the VO's tracked features) and
  ``camera/image/tracks`` (each feature's last ``TRACK_LENGTH`` positions as a line) when the VO runs in the
  command (``fusion vo``; ``run``/``compare`` when they compute it); when they reuse a ``fusion vo`` output
  the frames go in without tracks;
- ``world/<estimate>/live`` (a point over time, every ``LIVE_PERIOD_S`` of data) as the estimates come
  (``run``; ``stream`` from the service's messages): what ``--rerun-spawn`` shows while it runs;
- time series ``plots/<estimate>/error_north_m``, ``sigma3_north_m``, ``nees``; ``plots/gnss/sigma_h_m``;
  ``plots/vo/tracked``, ``plots/vo/inliers``, ``plots/vo/parallax_px``.

Time series go in one ``send_columns`` call each, not one log call per sample; only camera frames are
logged one by one (one image each), and the live estimates. The recording carries a blueprint
(:func:`blueprint`): the map, the error plot and the camera side by side.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from fusion.errors import FusionError

IMAGE_MAX_WIDTH = 640  # camera frames wider than this (after image_scale) are scaled down, the tracks with them
IMAGE_SCALE = 0.25  # default size of the camera frames in a recording, a fraction of the original
TRACK_LENGTH = 10  # frames of each feature's track drawn as a line
LIVE_PERIOD_S = 0.1  # data time between two live estimates logged [s]


def blueprint(camera: bool = True):
    """The layout a recording opens with, side by side: the NED map; the errors (north/east error, 3-sigma,
    NEES of each estimate) over the sensors' time series (GNSS sigma, VO quality); the camera with its tracks."""
    import rerun.blueprint as rrb

    plots = rrb.Vertical(
        rrb.TimeSeriesView(origin="plots", name="errors", contents=["+ $origin/**", "- $origin/gnss/**",
                                                                    "- $origin/vo/**"]),
        rrb.TimeSeriesView(origin="plots", name="sensors", contents=["+ $origin/gnss/**", "+ $origin/vo/**"]),
        row_shares=[2, 1])
    views = [rrb.Spatial3DView(origin="world", name="map (NED)"), plots]
    if camera:
        views.append(rrb.Spatial2DView(origin="camera", name="camera"))
    return rrb.Blueprint(rrb.Horizontal(*views, column_shares=[3, 2, 2][: len(views)]), collapse_panels=True)


PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75)]


def _temporary_name(path: Path, outside: Path | None) -> Path:
    """Where a recording is written until it is complete: next to ``path``, or in its nearest existing
    ancestor, never inside ``outside`` (a command's output folder, which is built aside and swapped in whole
    while the recording is open: ``--rerun OUT/rec.rrd``)."""
    d = path.parent.absolute()
    out = Path(outside).absolute() if outside is not None else None
    while not d.is_dir() or (out is not None and (d == out or out in d.parents)):
        d = d.parent
    return d / f".{path.name}.{os.getpid()}.tmp"


def live_filter():
    """``keep(t)``: True for the first estimate and then one every :data:`LIVE_PERIOD_S` of data time."""
    last = [-np.inf]

    def keep(t: float) -> bool:
        if t - last[0] >= LIVE_PERIOD_S - 1e-9:
            last[0] = t
            return True
        return False

    return keep


class RerunLogger:
    """One recording: to a file (``path``, written atomically), a spawned viewer (``spawn``), or, with
    neither, to memory (:meth:`memory`, for tests)."""

    def __init__(self, path: Path | None, spawn: bool = False, application_id: str = "fusion", camera: bool = True,
                 image_scale: float = IMAGE_SCALE, outside: Path | None = None):
        import rerun as rr

        if not 0 < image_scale <= 1:
            raise FusionError(f"--rerun-image-scale {image_scale:g}: expected a fraction in (0, 1]")
        self.rr = rr
        self.image_scale = float(image_scale)
        self._tracks: dict[int, list] = {}
        self.rec = rr.RecordingStream(application_id)
        self._memory = self.rec.memory_recording() if path is None and not spawn else None
        self.path_out = Path(path) if path is not None else None
        self._tmp = None
        if self.path_out is not None:  # written to a temporary file, renamed on close (atomic)
            self._tmp = _temporary_name(self.path_out, outside)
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
        self.path(f"world/{name}", tr.t, tr.p_ned, PALETTE[k % len(PALETTE)])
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

    def frame(self, t: float, image: np.ndarray | None, pts: np.ndarray | None = None,
              ids: np.ndarray | None = None) -> None:
        """One camera frame at ``image_scale`` with the VO's features ``pts`` (N, 2) [px of the original image]
        and, given their track ``ids``, each track's last :data:`TRACK_LENGTH` positions as a line."""
        rr = self.rr
        if image is None:
            return
        self.rec.set_time("time", duration=float(t))
        scale = min(self.image_scale, IMAGE_MAX_WIDTH / image.shape[1])
        if scale < 1.0:
            import cv2

            image = cv2.resize(image, (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))),
                               interpolation=cv2.INTER_AREA)
        self.rec.log("camera/image", rr.Image(image).compress(jpeg_quality=80))
        if pts is None or not len(pts):
            self._tracks = {}
            return
        p = np.asarray(pts, float) * scale
        self.rec.log("camera/image/keypoints", rr.Points2D(p, radii=1.5, colors=[(0, 255, 0)]))
        if ids is None:
            return
        hist = {}
        for i, xy in zip(np.asarray(ids).tolist(), p):
            hist[i] = (self._tracks.get(i, []) + [xy])[-TRACK_LENGTH:]
        self._tracks = hist  # (tracks lost this frame are dropped)
        lines = [np.array(h) for h in hist.values() if len(h) > 1]
        if lines:
            self.rec.log("camera/image/tracks", rr.LineStrips2D(lines, radii=0.5, colors=[(255, 200, 0)]))

    def live(self, name: str):
        """An ``on_estimates`` callback for :func:`fusion.tools.pipeline.replay`: the filtered estimates as
        they come, one every :data:`LIVE_PERIOD_S` of data, at ``world/<name>/live``."""
        keep = live_filter()

        def on_estimates(estimates) -> None:
            for e in estimates:
                if str(e.kind) == "filtered" and keep(e.t):
                    self.live_point(name, e.t, e.ned_p_body)

        return on_estimates

    def live_messages(self, name: str):
        """An ``on_message`` callback for :func:`fusion.client.stream_dataset`: the service's ``estimate``
        messages (its filtered estimates) as they come, as :meth:`live` does."""
        keep = live_filter()

        def on_message(msg: dict) -> None:
            if msg.get("type") == "estimate" and keep(float(msg["t"])):
                self.live_point(name, float(msg["t"]), msg["p_ned"])

        return on_message

    def tum_path(self, name: str, path: Path, k: int = 0) -> None:
        """A finished trajectory from a TUM file (``fusion stream``'s outputs) as ``world/<name>``."""
        from fusion.tools.tum import read_tum

        t, p, _ = read_tum(path)
        if len(t):
            self.path(f"world/{name}", t, p, PALETTE[k % len(PALETTE)])

    def live_point(self, name: str, t: float, p_ned) -> None:
        self.rec.set_time("time", duration=float(t))
        self.rec.log(f"world/{name}/live", self.rr.Points3D([np.asarray(p_ned, float)], radii=0.5,
                                                             colors=[(255, 0, 255)]))

    def memory(self):
        """The recording so far as an in-memory recording (a logger opened with no file and no viewer)."""
        if self._memory is None:
            raise ValueError("this logger writes a file or a viewer, not memory")
        self.rec.flush()
        return self._memory

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        if self._tmp is not None:
            self.path_out.parent.mkdir(parents=True, exist_ok=True)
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
        klt = getattr(vo, "klt", None)
        if klt is not None and len(klt.tracks):
            logger.frame(quality.t, image, klt.tracks.pts, klt.tracks.ids)
        else:
            logger.frame(quality.t, image)

    return on_frame


def camera_frames(logger: RerunLogger, ds) -> int:
    """The dataset's camera frames without tracks (``run``/``compare`` reusing a ``fusion vo`` output):
    every frame of the camera stream. Returns how many."""
    import cv2

    from fusion.tools.vo_run import camera_of

    try:
        sensor = camera_of(ds)
    except FusionError:
        return 0
    stream = ds.recording.streams[sensor.id]
    n = 0
    for t, rel in zip(stream.stamp_s, stream.image_path):
        img = cv2.imread(str(ds.root / rel), cv2.IMREAD_GRAYSCALE)
        if img is not None:
            logger.frame(float(t), img)
            n += 1
    return n


def count_rows(path: Path) -> dict[str, int]:
    """Rows per entity of a recording, read back with Rerun's own reader."""
    from collections import Counter

    from rerun.chunk import RrdReader

    c: Counter = Counter()
    for chunk in RrdReader(str(path)).stream():
        c[chunk.entity_path] += chunk.num_rows
    return dict(c)
