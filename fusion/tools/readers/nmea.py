"""NMEA 0183 logs (GGA, RMC, GST) parsed with pynmea2.

Sentences of one epoch (same UTC time of day) are merged into one fix:
- GGA: latitude, longitude, fix quality, satellites, HDOP, altitude; the ellipsoidal height is
  ``altitude (MSL) + geoid separation``.
- GST: 1-sigma latitude/longitude/altitude errors [m] -> ``sigma_n/e/d``.
- RMC: date (for the absolute time), speed over ground [knots -> m/s], course over ground [deg].

Time: UTC seconds since the Unix epoch when an RMC date is known, else seconds of the day. A log that
crosses midnight without dates is rejected. A fix needs a GGA; epochs with only RMC/GST are not fixes.

Real logs start or end mid-sentence and carry corrupt lines; such lines (bad checksum, unparsable) are
skipped and *reported* with their line numbers (``NmeaReport``). ``strict=True`` turns the first one into
an error instead.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pynmea2

from fusion.core.measurements import GnssStream, Recording
from fusion.errors import DataError
from fusion.tools.dataset import Dataset, DatasetMeta, DatumMeta, Sensor

KNOT_MPS = 1852.0 / 3600.0


@dataclass
class NmeaReport:
    sentences: dict[str, int] = field(default_factory=dict)
    skipped: list[tuple[int, str]] = field(default_factory=list)  # (line, reason)
    epochs_without_gga: int = 0


def parse(path: str | Path, *, strict: bool = False) -> tuple[GnssStream, NmeaReport]:
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii", errors="replace").splitlines()
    except FileNotFoundError:
        raise DataError.at(path, None, None, "file not found") from None
    except IsADirectoryError:
        raise DataError.at(path, None, None, "is a folder, expected an NMEA log file") from None
    report = NmeaReport()
    epochs: dict[dt.time, dict] = {}
    order: list[dt.time] = []
    date: dt.date | None = None
    for i, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        try:
            msg = pynmea2.parse(s, check=True)
        except (pynmea2.ParseError, pynmea2.ChecksumError, ValueError, AttributeError, TypeError) as exc:
            reason = str(exc).split("\n")[0][:120] or type(exc).__name__
            if strict:
                raise DataError.at(path, i, None, f"malformed NMEA sentence: {reason}") from None
            report.skipped.append((i, reason))
            continue
        kind = msg.sentence_type
        report.sentences[kind] = report.sentences.get(kind, 0) + 1
        stamp = getattr(msg, "timestamp", None)
        if kind not in ("GGA", "RMC", "GST") or stamp is None:
            continue
        if stamp not in epochs:
            epochs[stamp] = {"line": i}
            order.append(stamp)
        e = epochs[stamp]
        try:
            if kind == "GGA":
                e.update(lat=msg.latitude, lon=msg.longitude, quality=int(msg.gps_qual or 0),
                         sats=_num(msg.num_sats), hdop=_num(msg.horizontal_dil),
                         alt=_num(msg.altitude) + (_num(msg.geo_sep) if msg.geo_sep else 0.0), gga_line=i)
            elif kind == "RMC":
                if msg.datestamp:
                    date = msg.datestamp
                    e["date"] = msg.datestamp
                e.update(speed=_num(msg.spd_over_grnd) * KNOT_MPS, course=_num(msg.true_course))
            elif kind == "GST":
                e.update(sn=_num(msg.std_dev_latitude), se=_num(msg.std_dev_longitude), sd=_num(msg.std_dev_altitude))
        except (ValueError, TypeError) as exc:
            if strict:
                raise DataError.at(path, i, None, f"bad {kind} field: {exc}") from None
            report.skipped.append((i, f"bad {kind} field: {exc}"))
    rows = []
    last_date = date
    for stamp in order:
        e = epochs[stamp]
        if "gga_line" not in e:
            report.epochs_without_gga += 1
            continue
        d = e.get("date", last_date)
        if d is not None:
            last_date = d
            t = dt.datetime.combine(d, stamp.replace(tzinfo=None), tzinfo=dt.timezone.utc).timestamp()
        else:
            t = stamp.hour * 3600 + stamp.minute * 60 + stamp.second + stamp.microsecond * 1e-6
        rows.append((t, e))
    if not rows:
        raise DataError.at(path, None, None, "no GGA fix found")
    t = np.array([r[0] for r in rows])
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        e = rows[bad[0] + 1][1]
        raise DataError.at(path, e["gga_line"], "time", "duplicate or non-monotonic epoch time (midnight without RMC date?)")

    def col(key):
        return np.array([r[1].get(key, np.nan) for r in rows], dtype=float)

    for key, lo, hi in (("lat", -90, 90), ("lon", -180, 180), ("hdop", 0, 99.99)):
        v = col(key)
        out = np.flatnonzero(np.isfinite(v) & ((v < lo) | (v > hi)))
        if len(out):
            raise DataError.at(path, rows[out[0]][1]["gga_line"], key, f"impossible value {v[out[0]]}")
    gnss = GnssStream(t, col("lat"), col("lon"), col("alt"), col("quality").astype(np.int64), col("sats"),
                      col("hdop"), np.column_stack([col("sn"), col("se"), col("sd")]), col("speed"),
                      np.radians(col("course")), sensor_id="gnss0")
    return gnss, report


def _num(v) -> float:
    if v in (None, ""):
        return float("nan")
    return float(v)


def convert(src: str | Path, *, strict: bool = False, ground_truth: str | Path | None = None,
            find_ground_truth: bool = True) -> tuple[Dataset, NmeaReport]:
    """The NMEA log as a GNSS-only dataset (datum: the first fix of non-zero quality). Ground truth: a 4Seasons
    ``GNSSPoses.txt`` (``ground_truth``: the file or its folder; else, with ``find_ground_truth``, one next to
    the log) in the dataset's NED frame (:mod:`fusion.tools.readers.four_seasons`)."""
    from fusion.core.geodesy import Datum
    from fusion.tools.dataset import GroundTruthMeta
    from fusion.tools.readers import four_seasons

    src = Path(src)
    gnss, report = parse(src, strict=strict)
    ok = np.flatnonzero(gnss.fix_quality > 0)
    if not len(ok):
        raise DataError.at(src, None, "quality", "no fix of non-zero quality to take the datum from")
    i = ok[0]
    skipped = f"{len(report.skipped)} malformed lines skipped" + (
        f" (first at line {report.skipped[0][0]}: {report.skipped[0][1]})" if report.skipped else "")
    gt_path = None
    if ground_truth is not None:
        gt_path = four_seasons.find(ground_truth)
        if gt_path is None:
            raise DataError.at(ground_truth, None, None, f"expected a 4Seasons {four_seasons.POSES} (or its folder) "
                               f"with {four_seasons.TRANSFORMS} next to it")
    elif find_ground_truth:
        gt_path = four_seasons.find(src)
    datum = DatumMeta(lat_deg=float(gnss.lat_deg[i]), lon_deg=float(gnss.lon_deg[i]), alt_m=float(gnss.alt_m[i]))
    gt = four_seasons.read_ground_truth(gt_path, Datum(datum.lat_deg, datum.lon_deg, datum.alt_m)) if gt_path else None
    notes = {}
    if gt is not None:
        notes["ground_truth_source"] = (f"{gt_path} and {four_seasons.TRANSFORMS} (4Seasons reference poses of cam0, "
                                        "body axes FRD, in this NED frame; no lever arm to the antenna is given)")
    meta = DatasetMeta(
        name=f"nmea-{src.stem}", description="GNSS from an NMEA 0183 log (GGA/RMC/GST)", source=str(src),
        master_clock="gnss", datum=datum,
        sensors=[Sensor(id="gnss0", kind="gnss", file="gnss.csv", description="NMEA receiver")],
        notes={"nmea_sentences": ", ".join(f"{k}={v}" for k, v in sorted(report.sentences.items())),
               "nmea_skipped": skipped, "time": "UTC seconds since 1970 (RMC date) or seconds of day", **notes},
        ground_truth=GroundTruthMeta(description="4Seasons GNSSPoses.txt: cam0 reference poses (VIO + RTK GNSS "
                                                 "fusion), body axes FRD") if gt is not None else None)
    return Dataset(meta, Recording({"gnss0": gnss}, gt)), report
