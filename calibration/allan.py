"""Overlapping Allan deviation and the IEEE Std 952 noise read-offs (no IO).

``sigma^2(tau) = 1 / (2 tau^2 (N - 2m)) * sum_k (theta_{k+2m} - 2 theta_{k+m} + theta_k)^2`` with
``theta`` the integrated signal and ``tau = m / rate`` (IEEE Std 952-1997, eq. C.5; the overlapping
estimator). Cluster sizes are octave-spaced (``m = 1, 2, 4, ...`` up to ``N / 4`` by default, so the longest
cluster still has about four independent samples), plus optional in-between points.

The read-offs come from the three straight lines of a log-log Allan plot (IEEE 952, C.1):

- white noise ``N`` (angle / velocity random walk): slope -1/2, ``sigma(tau) = N / sqrt(tau)``, read at
  ``tau = 1 s``. The line is fitted (fixed slope, least squares in log) to the clusters whose local slope is
  within 0.15 of -1/2, the run of them nearest to 1 s;
- bias instability ``B``: slope 0 at the minimum, ``sigma_min = B * sqrt(2 ln 2 / pi) = 0.664 B``;
- rate random walk ``K``: slope +1/2, ``sigma(tau) = K sqrt(tau / 3)``, read at ``tau = 3 s``, fitted to the
  clusters after the minimum whose local slope is within 0.15 of +1/2. When the log is too short to show
  that slope, ``K`` is the upper bound allowed by the longest cluster (``sigma(tau_max) sqrt(3 / tau_max)``)
  and is flagged as a bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BIAS_INSTABILITY_FACTOR = float(np.sqrt(2.0 * np.log(2.0) / np.pi))  # 0.664


def cluster_sizes(n: int, points_per_octave: int = 1, max_fraction: float = 0.25) -> np.ndarray:
    """Octave-spaced cluster sizes ``m`` (unique integers) up to ``max_fraction * n``."""
    top = np.log2(max(n * max_fraction, 1.0))
    m = np.unique(np.floor(2.0 ** np.arange(0.0, top + 1e-9, 1.0 / points_per_octave)).astype(np.int64))
    return m[(m >= 1) & (m <= n * max_fraction)]


def overlapping_adev(x: np.ndarray, rate_hz: float, m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of rate samples ``x`` (N,) or (N, k) -> ``(tau [s], adev (M,) or (M, k))``."""
    x = np.asarray(x, float)
    one = x.ndim == 1
    x2 = x[:, None] if one else x
    n = x2.shape[0]
    if m is None:
        m = cluster_sizes(n)
    m = np.asarray(m, np.int64)
    if n < 3 or not len(m):
        raise ValueError("need at least 3 samples for an Allan deviation")
    dt = 1.0 / rate_hz
    out = np.empty((len(m), x2.shape[1]))
    # one axis at a time on contiguous arrays, two preallocated work buffers: fresh temporaries per cluster
    # size cost as much as the arithmetic
    theta = np.empty(n + 1)
    buf_d, buf_e = np.empty(n + 1), np.empty(n + 1)
    for j in range(x2.shape[1]):
        col = np.ascontiguousarray(x2[:, j])
        theta[0] = 0.0
        np.cumsum(col - col.mean(), out=theta[1:])  # the mean does not change the result, keeps theta small
        theta *= dt
        for i, mi in enumerate(m):
            length = n + 1 - 2 * mi
            d, e = buf_d[:length], buf_e[:length]
            np.add(theta[2 * mi:], theta[:length], out=d)
            np.multiply(theta[mi:mi + length], 2.0, out=e)
            d -= e  # theta_{k+2m} - 2 theta_{k+m} + theta_k
            tau = mi * dt
            out[i, j] = np.sqrt(np.dot(d, d) / (2.0 * tau * tau * length))
    tau = m * dt
    return tau, (out[:, 0] if one else out)


@dataclass(frozen=True)
class NoiseFit:
    """Read-offs of one axis, in the signal's unit ``u``: ``white`` N [u/sqrt(Hz)] = [u s^0.5],
    ``bias_instability`` B [u], ``random_walk`` K [u/s/sqrt(Hz)] = [u s^-0.5]."""

    white: float
    bias_instability: float
    random_walk: float
    random_walk_is_bound: bool  # True: K not seen in the data, the value is an upper bound
    adev_min: float
    tau_min_s: float
    white_taus_s: tuple[float, float]  # tau range of the clusters the -1/2 line was fitted to
    random_walk_taus_s: tuple[float, float]  # same for the +1/2 line (NaN, NaN when a bound)
    slope_white: float  # mean local slope over the clusters used (about -0.5)
    slope_random_walk: float  # (about +0.5; NaN when a bound)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    idx = np.flatnonzero(mask)
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(idx) else []


def fit_noise(tau: np.ndarray, adev: np.ndarray, tolerance: float = 0.15) -> NoiseFit:
    """The three IEEE 952 read-offs of one axis (see the module docstring)."""
    tau, adev = np.asarray(tau, float), np.asarray(adev, float)
    lt, la = np.log10(tau), np.log10(adev)
    slope = np.gradient(la, lt)  # local slope at each cluster
    i_min = int(np.argmin(adev))
    runs = [r for r in _runs(np.abs(slope + 0.5) < tolerance) if r[0] <= max(i_min, 1)]
    if runs:
        run = min(runs, key=lambda r: np.min(np.abs(lt[r])))  # the run nearest to tau = 1 s
        white = float(10 ** np.mean(la[run] + 0.5 * lt[run]))
        white_taus, s_white = (float(tau[run[0]]), float(tau[run[-1]])), float(slope[run].mean())
    else:  # no -1/2 region (heavily filtered or quantised data): read sigma(1 s) directly
        white = float(10 ** np.interp(0.0, lt, la))
        white_taus, s_white = (float("nan"), float("nan")), float(np.interp(0.0, lt, slope))
    runs = [r for r in _runs(np.abs(slope - 0.5) < tolerance) if r[-1] > i_min]
    if runs:
        run = max(runs, key=len)
        run = run[run > i_min]
        rw = float(10 ** np.mean(la[run] - 0.5 * lt[run] + 0.5 * np.log10(3.0)))
        rw_taus, s_rw, bound = (float(tau[run[0]]), float(tau[run[-1]])), float(slope[run].mean()), False
    else:
        rw = float(adev[-1] * np.sqrt(3.0 / tau[-1]))
        rw_taus, s_rw, bound = (float("nan"), float("nan")), float("nan"), True
    return NoiseFit(white, float(adev[i_min] / BIAS_INSTABILITY_FACTOR), rw, bound, float(adev[i_min]),
                    float(tau[i_min]), white_taus, rw_taus, s_white, s_rw)


def model_adev(fit: NoiseFit, tau: np.ndarray) -> dict[str, np.ndarray]:
    """The three read-off lines, for plots."""
    tau = np.asarray(tau, float)
    return {"white (slope -1/2)": fit.white / np.sqrt(tau),
            "bias instability (slope 0)": np.full_like(tau, fit.adev_min),
            "rate random walk (slope +1/2)": fit.random_walk * np.sqrt(tau / 3.0)}
