"""Rotation conventions and geodetic <-> NED, against independent formulas."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fusion.core import frames as fr
from fusion.core.geodesy import Datum, ecef_to_ned_rotation, geodetic_point_to_ned, geodetic_to_ned, ned_to_geodetic

angles = st.tuples(st.floats(-np.pi, np.pi), st.floats(-1.5, 1.5), st.floats(-np.pi, np.pi))


@given(angles)
def test_euler_round_trip(ypr):
    R = fr.euler_zyx_to_rot(*ypr)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.allclose(fr.rot_to_euler_zyx(R), ypr, atol=1e-9)


def test_euler_of_one_rotation_equals_the_array_form_bit_for_bit():
    """One 3x3 rotation takes a scalar path (math on its floats); it gives what the batch form gives, bit for
    bit, at the gimbal lock and with a non-finite entry too."""
    rng = np.random.default_rng(3)
    Rs = [fr.euler_zyx_to_rot(*a) for a in rng.uniform([-np.pi, -1.57, -np.pi], [np.pi, 1.57, np.pi], (500, 3))]
    Rs += [fr.euler_zyx_to_rot(0.3, np.pi / 2, 0.1), fr.euler_zyx_to_rot(-2.0, -np.pi / 2, 1.0), np.eye(3) * 1.0000001,
           np.where(np.eye(3) > 0, np.nan, 0.0)]
    batch = fr.rot_to_euler_zyx(np.array(Rs))
    one = np.array([fr.rot_to_euler_zyx(R) for R in Rs])
    assert np.array_equal(one, batch, equal_nan=True)


@given(angles)
def test_quaternion_round_trip_and_product(ypr):
    R = fr.euler_zyx_to_rot(*ypr)
    q = fr.rot_to_quat_wxyz(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert np.allclose(fr.quat_wxyz_to_rot(q), R, atol=1e-12)
    # Hamilton product composes like matrices: R(a*b) = R(a) R(b)
    q2 = fr.rot_to_quat_wxyz(fr.euler_zyx_to_rot(0.3, -0.2, 0.1))
    assert np.allclose(fr.quat_wxyz_to_rot(fr.quat_multiply(q, q2)), R @ fr.quat_wxyz_to_rot(q2), atol=1e-12)


def test_euler_convention_is_zyx_frd():
    # yaw 90 deg: body x (forward) points east
    assert np.allclose(fr.euler_zyx_to_rot(np.pi / 2, 0, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # pitch +10 deg (nose up): body x has a negative down component
    assert fr.euler_zyx_to_rot(0, np.radians(10), 0)[2, 0] < 0


def test_wrap_and_slerp():
    assert np.allclose(fr.wrap_angle(np.array([np.pi, -np.pi, 3 * np.pi + 0.1])), [-np.pi, -np.pi, -np.pi + 0.1])
    q0 = fr.rot_to_quat_wxyz(fr.rot_z(0.0))
    q1 = fr.rot_to_quat_wxyz(fr.rot_z(1.0))
    mid = fr.slerp_wxyz(np.array([0.25]), np.array([0.0, 1.0]), np.stack([q0, q1]))
    assert np.allclose(fr.rot_to_euler_zyx(fr.quat_wxyz_to_rot(mid))[0], [0.25, 0, 0], atol=1e-12)


def _geodetic_to_ecef(lat, lon, h):
    """WGS-84 closed form, written independently of pymap3d."""
    a, e2 = 6378137.0, 6.69437999014e-3
    lat, lon = np.radians(lat), np.radians(lon)
    N = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    return np.stack([(N + h) * np.cos(lat) * np.cos(lon), (N + h) * np.cos(lat) * np.sin(lon),
                     (N * (1 - e2) + h) * np.sin(lat)], -1)


lat_st = st.floats(-89.0, 89.0)
lon_st = st.floats(-180.0, 180.0)


@settings(max_examples=200, deadline=None)
@given(lat_st, lon_st, st.floats(-100, 3000), st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-200, 200))
def test_geodetic_ned_round_trip_and_independent_formula(lat0, lon0, h0, dn, de, dd):
    datum = Datum(lat0, lon0, h0)
    ned = np.array([dn, de, dd])
    lat, lon, h = ned_to_geodetic(ned, datum)
    back = geodetic_to_ned(lat, lon, h, datum)
    assert np.allclose(back, ned, atol=1e-6)  # round trip at 1e-6 m
    # independent: ECEF difference rotated into NED at the datum
    ned_ind = ecef_to_ned_rotation(datum) @ (_geodetic_to_ecef(lat, lon, h) - _geodetic_to_ecef(lat0, lon0, h0))
    assert np.allclose(ned_ind, ned, atol=1e-6)
    # one point (the live GNSS fix's path): what the array form gives, bit for bit
    assert np.array_equal(geodetic_point_to_ned(float(lat), float(lon), float(h), datum),
                          geodetic_to_ned(np.array([lat]), np.array([lon]), np.array([h]), datum)[0])


def test_rot_to_quat_of_one_matrix_equals_the_batch_form_bit_for_bit():
    """``rot_to_quat_wxyz`` of one matrix takes a path in Python floats (a per-estimate cost in the service);
    it must give what the array form gives for a batch, bit for bit: random rotations, rotations near the
    identity and near 180 degrees (every branch of Shepperd's method), the axis permutations; a non-finite
    matrix falls back to the array form."""
    rng = np.random.default_rng(7)
    q = rng.normal(size=(6000, 4))
    q[:2000, 1:] *= 1e-6  # near the identity (the trace branch)
    q[2000:4000, 0] *= 1e-7  # near 180 degrees (the diagonal branches)
    Rs = list(fr.quat_wxyz_to_rot(q)) + [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
                                          np.diag([-1.0, -1.0, 1.0]), np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]])]
    batch = fr.rot_to_quat_wxyz(np.array(Rs))
    one = np.array([fr.rot_to_quat_wxyz(R) for R in Rs])
    assert np.array_equal(one, batch)
    bad = np.full((3, 3), np.nan)
    assert np.all(np.isnan(fr.rot_to_quat_wxyz(bad))) and np.all(np.isnan(fr.rot_to_quat_wxyz(bad[None])[0]))
