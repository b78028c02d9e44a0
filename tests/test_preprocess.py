"""Pre-processing against closed forms: IIR step response and delay, compensation, frames, images."""

import numpy as np
import pytest

from calibration.camera_model import CameraModel
from calibration.imu_model import ImuCalibration, SensorErrorModel, TemperatureTable
from fusion.config import LowPassConfig
from fusion.core.frames import euler_zyx_to_rot, rot_to_euler_zyx
from fusion.core.measurements import ImuStream
from fusion.core.preprocess import (body_rates_to_euler_rates, iir_lowpass, lowpass_group_delay_s, preprocess_imu,
                                    rotate_to_ned)
from vo.image import preprocess_image


@pytest.mark.parametrize("alpha", [0.1, 0.5, 0.9])
def test_iir_step_response_matches_closed_form(alpha):
    k = np.arange(50)
    y = iir_lowpass(np.ones((50, 1)), alpha, init_with_first_sample=False)[:, 0]
    assert np.allclose(y, 1 - alpha ** (k + 1), atol=1e-12)  # y_k = 1 - a^(k+1)
    # initialised with the first sample there is no transient
    assert np.allclose(iir_lowpass(np.ones((50, 1)), alpha)[:, 0], 1.0, atol=1e-12)


@pytest.mark.parametrize("alpha", [0.3, 0.8])
def test_iir_ramp_lag_equals_group_delay(alpha):
    dt = 0.01
    t = np.arange(2000) * dt
    y = iir_lowpass(t[:, None], alpha)[:, 0]
    lag = t[-1] - y[-1]  # a ramp lags by the DC group delay in steady state
    assert lag == pytest.approx(lowpass_group_delay_s(alpha, dt), rel=1e-9)
    assert lowpass_group_delay_s(alpha, dt) == pytest.approx(alpha / (1 - alpha) * dt)


def test_compensation_removes_static_aging_and_temperature_terms():
    n = 1000
    t = np.linspace(100.0, 200.0, n)
    temp = np.linspace(10.0, 50.0, n)
    table = TemperatureTable(temperature_c=[0, 20, 40], offset=[(0, 0, 0), (0.01, 0.02, 0.03), (0.03, 0.0, -0.01)])
    acc_err = SensorErrorModel(static_bias=(0.1, -0.2, 0.05), aging_rate=(1e-4, 0, -2e-4), temperature_table=table)
    gyr_err = SensorErrorModel(static_bias=(0.001, 0.002, -0.003))
    cal = ImuCalibration(calibration_time_s=50.0, accelerometer=acc_err, gyroscope=gyr_err)
    true_acc = np.column_stack([np.sin(t), np.cos(t), np.full(n, -9.81)])
    true_gyr = np.column_stack([0.1 * np.sin(t), np.zeros(n), np.full(n, 0.05)])
    # the document's model: a_IMU = a + beta_0 + lambda (t - t_cal) + L(T)
    off = np.interp(np.clip(temp, 0, 40), [0, 20, 40], [0.01 * 0 + 0, 0.01, 0.03])
    beta_a = np.array([0.1, -0.2, 0.05]) + np.outer(t - 50.0, [1e-4, 0, -2e-4])
    beta_a += np.column_stack([off, np.interp(temp, [0, 20, 40], [0, 0.02, 0.0]), np.interp(temp, [0, 20, 40], [0, 0.03, -0.01])])
    raw = ImuStream(t, true_acc + beta_a, true_gyr + [0.001, 0.002, -0.003], temp)
    out, report = preprocess_imu(raw, LowPassConfig(enabled=False), cal)
    assert np.allclose(out.accel_mps2, true_acc, atol=1e-12)
    assert np.allclose(out.gyro_radps, true_gyr, atol=1e-12)
    assert report.calibration_applied and report.lowpass_delay_s == 0.0


def test_temperature_table_holds_end_values_outside_range():
    table = TemperatureTable(temperature_c=[0, 40], offset=[(0, 0, 0), (1, 2, 3)])
    assert np.allclose(table(np.array([-20.0, 80.0, 20.0])), [[0, 0, 0], [1, 2, 3], [0.5, 1, 1.5]])


def test_rotate_to_ned_and_euler_rates_against_numeric_derivative():
    ypr0 = np.array([0.4, 0.2, -0.3])
    body_omega = np.array([0.05, -0.02, 0.1])
    # propagate R with a tiny step using the exact exponential of the body rate
    h = 1e-6
    w = body_omega * h
    th = np.linalg.norm(w)
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / th
    dR = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
    R0 = euler_zyx_to_rot(*ypr0)
    numeric = (rot_to_euler_zyx(R0 @ dR) - ypr0) / h
    assert np.allclose(body_rates_to_euler_rates(ypr0, body_omega), numeric, atol=1e-6)
    assert np.allclose(rotate_to_ned(R0, np.array([1.0, 0, 0])), R0[:, 0])


def test_image_grey_downsample_scales_intrinsics_consistently():
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    cam = CameraModel(K, np.zeros(5), 640, 480)
    img = np.zeros((480, 640, 3), np.uint8)
    X = np.array([0.304, -0.208, 4.0])  # projects to (357.5, 213.5): the centre of the block below
    u, v = (K @ X / X[2])[:2]
    assert np.allclose([u, v], [357.5, 213.5])
    img[210:218, 354:362] = 255  # an 8x8 white block centred on (357.5, 213.5)
    grey, cam2 = preprocess_image(img, cam, grey=True, factor=2)
    assert grey.shape == (240, 320) and cam2.width == 320 and cam2.height == 240
    u2, v2 = (cam2.K @ X / X[2])[:2]
    ys, xs = np.nonzero(grey > 0)
    w = grey[ys, xs].astype(float)
    centroid = np.array([np.sum(xs * w), np.sum(ys * w)]) / w.sum()
    assert np.allclose(centroid, [u2, v2], atol=1e-9)  # the block's centre lands where the scaled K projects it
    with pytest.raises(ValueError, match="calibration is 640x480"):
        preprocess_image(np.zeros((100, 100), np.uint8), cam)
