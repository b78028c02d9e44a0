"""Geodetic latitude/longitude/altitude <-> local NED about a datum (the one pymap3d adapter).

The document's ``C(c_lat, c_long)`` (seed, "GNSS pre-processing") is this map restricted to north/east.
Latitude and longitude are in degrees only at this boundary; altitude is ellipsoidal (WGS-84) metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymap3d


@dataclass(frozen=True, slots=True)
class Datum:
    """Origin of the local NED frame. ``lat_deg``/``lon_deg`` [deg], ``alt_m`` [m, WGS-84 ellipsoid]."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat_deg <= 90.0 and -180.0 <= self.lon_deg <= 360.0 and np.isfinite(self.alt_m)):
            raise ValueError(f"invalid datum {self}")


def geodetic_to_ned(lat_deg, lon_deg, alt_m, datum: Datum) -> np.ndarray:
    """Return ``(..., 3)`` NED positions [m] of geodetic points about ``datum``."""
    n, e, d = pymap3d.geodetic2ned(
        np.asarray(lat_deg, float), np.asarray(lon_deg, float), np.asarray(alt_m, float),
        datum.lat_deg, datum.lon_deg, datum.alt_m)
    return np.stack([np.asarray(n), np.asarray(e), np.asarray(d)], axis=-1)


def geodetic_point_to_ned(lat_deg: float, lon_deg: float, alt_m: float, datum: Datum) -> np.ndarray:
    """:func:`geodetic_to_ned` of one point, ``(3,)``: pymap3d on floats (a third of the time of the
    one-element arrays, the same numbers)."""
    return np.array(pymap3d.geodetic2ned(float(lat_deg), float(lon_deg), float(alt_m),
                                         datum.lat_deg, datum.lon_deg, datum.alt_m), float)


def ned_to_geodetic(ned_p: np.ndarray, datum: Datum) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`geodetic_to_ned`: ``(lat_deg, lon_deg, alt_m)``."""
    ned_p = np.asarray(ned_p, float)
    lat, lon, alt = pymap3d.ned2geodetic(ned_p[..., 0], ned_p[..., 1], ned_p[..., 2],
                                         datum.lat_deg, datum.lon_deg, datum.alt_m)
    return np.asarray(lat), np.asarray(lon), np.asarray(alt)


def ecef_to_ned_rotation(datum: Datum) -> np.ndarray:
    """``ned_R_ecef`` at the datum."""
    lat, lon = np.radians(datum.lat_deg), np.radians(datum.lon_deg)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    return np.array([[-sl * co, -sl * so, cl], [-so, co, 0.0], [-cl * co, -cl * so, -sl]])


def ecef_to_ned(ecef_p: np.ndarray, datum: Datum) -> np.ndarray:
    ecef_p = np.asarray(ecef_p, float)
    n, e, d = pymap3d.ecef2ned(ecef_p[..., 0], ecef_p[..., 1], ecef_p[..., 2],
                               datum.lat_deg, datum.lon_deg, datum.alt_m)
    return np.stack([np.asarray(n), np.asarray(e), np.asarray(d)], axis=-1)
