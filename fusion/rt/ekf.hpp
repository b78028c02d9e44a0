// The document's real-time EKF (issue 19): the same corrected model as fusion/estimation/ekf.py, in C++17.
//
// State x = [P_E, P_N, psi, theta, phi, V_E, V_N] (+ a 5-element VO clone [P_E, P_N, psi, theta, phi]).
// ZYX Euler kinematics, analytic F = I + A dt, Q_d = G Qc G^T dt, Joseph-form updates gated by the NIS,
// yaw wrapped by one wrap_angle (Python's (a + pi) % (2 pi) - pi). Every parameter is passed in by the
// caller (the Python tool passes the shared sensor models, fusion/estimation/models.py): no tuned literal.
//
// Embedded shape: std::array storage only (no heap at all), no exceptions, no IO; T = double by default,
// float as the template argument. Header-only; fusion/rt/ekf_c.h is a plain C ABI over EkfSensorFusion<double>.
#pragma once

#include <array>
#include <cmath>
#include <cstdint>
#include <limits>

namespace fusion_rt {

constexpr int N_STATE = 7;
constexpr int N_CLONE = 5;
constexpr int N_MAX = N_STATE + N_CLONE;
constexpr int M_MAX = 4;  // rows of the largest update (VO: 3 rotation + 1 direction)
enum Idx : int { PE = 0, PN, PSI, THETA, PHI, VE, VN };

// sensor of a record; names as in Python's UpdateRecord.sensor
enum class Sensor : std::uint8_t { gnss = 0, vo_position = 1, wheel = 2, nonholonomic = 3, vo = 4 };
// why a measurement was refused: 0 accepted, 1 "nis", 2 "no_clone"; codes >= REASON_EXTERNAL are the caller's
// own (the Python runner maps them to the condition evaluator's strings: "fix_quality", "hdop", "status:...")
enum Reason : std::int32_t { REASON_NONE = 0, REASON_NIS = 1, REASON_NO_CLONE = 2, REASON_EXTERNAL = 16 };

template <typename T>
struct UpdateRecord {
  double t;  // [s] (double also in the float filter: a timestamp)
  Sensor sensor;
  std::int32_t m;  // number of innovation elements (0 when refused before the innovation was formed)
  std::array<T, M_MAX> innovation;
  T nis;
  T log_det_s;  // ln det S (NaN when refused before the innovation was formed)
  std::int32_t dof;
  bool accepted;
  std::int32_t reason;
};

template <typename T>
constexpr T pi_v() { return static_cast<T>(3.14159265358979323846264338327950288L); }

// Wrap to [-pi, pi): Python's float modulo (the result takes the sign of the divisor), then minus pi.
template <typename T>
inline T wrap_angle(T a) {
  const T pi = pi_v<T>();
  const T two_pi = T(2) * pi;
  T m = std::fmod(a + pi, two_pi);
  if (m != T(0)) {
    if (m < T(0)) m += two_pi;
  } else {
    m = std::copysign(T(0), two_pi);
  }
  return m - pi;
}

template <typename T>
using Mat3 = std::array<T, 9>;  // row-major

template <typename T>
inline Mat3<T> mul3(const Mat3<T>& a, const Mat3<T>& b) {
  Mat3<T> c{};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) c[3 * i + j] = a[3 * i] * b[j] + a[3 * i + 1] * b[3 + j] + a[3 * i + 2] * b[6 + j];
  return c;
}

template <typename T>
inline std::array<T, 3> mulv3(const Mat3<T>& a, const T* v) {
  return {a[0] * v[0] + a[1] * v[1] + a[2] * v[2], a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
          a[6] * v[0] + a[7] * v[1] + a[8] * v[2]};
}

// ned_R_body = Rz(yaw) Ry(pitch) Rx(roll) (fusion.core.frames.euler_zyx_to_rot: (Rz Ry) Rx)
template <typename T>
inline Mat3<T> euler_zyx_to_rot(T yaw, T pitch, T roll) {
  const T cs = std::cos(yaw), ss = std::sin(yaw), ct = std::cos(pitch), st = std::sin(pitch);
  const T cp = std::cos(roll), sp = std::sin(roll);
  const Mat3<T> Rz{cs, -ss, 0, ss, cs, 0, 0, 0, 1}, Ry{ct, 0, st, 0, 1, 0, -st, 0, ct}, Rx{1, 0, 0, 0, cp, -sp, 0, sp, cp};
  return mul3(mul3(Rz, Ry), Rx);
}

// fusion.core.frames.rot_to_euler_zyx: (yaw, pitch, roll)
template <typename T>
inline std::array<T, 3> rot_to_euler_zyx(const Mat3<T>& R) {
  T s = R[6];
  s = s < T(-1) ? T(-1) : (s > T(1) ? T(1) : s);
  return {std::atan2(R[3], R[0]), -std::asin(s), std::atan2(R[7], R[8])};
}

// R = Rz Ry Rx and its partial derivatives by psi, theta, phi (ekf.py: _rot_and_derivatives)
template <typename T>
struct RotDerivs {
  Mat3<T> R, dpsi, dth, dph;
};

template <typename T>
inline RotDerivs<T> rot_and_derivatives(T psi, T theta, T phi) {
  const T cs = std::cos(psi), ss = std::sin(psi), ct = std::cos(theta), st = std::sin(theta);
  const T cp = std::cos(phi), sp = std::sin(phi);
  const Mat3<T> Rz{cs, -ss, 0, ss, cs, 0, 0, 0, 1}, Ry{ct, 0, st, 0, 1, 0, -st, 0, ct}, Rx{1, 0, 0, 0, cp, -sp, 0, sp, cp};
  const Mat3<T> dRz{-ss, -cs, 0, cs, -ss, 0, 0, 0, 0}, dRy{-st, 0, ct, 0, 0, 0, -ct, 0, -st};
  const Mat3<T> dRx{0, 0, 0, 0, -sp, -cp, 0, cp, -sp};
  const Mat3<T> RyRx = mul3(Ry, Rx);
  return {mul3(Rz, RyRx), mul3(dRz, RyRx), mul3(mul3(Rz, dRy), Rx), mul3(mul3(Rz, Ry), dRx)};
}

template <typename T = double>
class EkfSensorFusion {
 public:
  using Record = UpdateRecord<T>;

  EkfSensorFusion() = default;
  // densities of the white noise driving the attitude [rad/s/sqrt(Hz)] and the velocity [m/s^2/sqrt(Hz)]
  EkfSensorFusion(T gyro_noise_density, T accel_noise_density) : gyro_nd_(gyro_noise_density), accel_nd_(accel_noise_density) {
    for (int i = 0; i < N_STATE; ++i) P_[i * N_MAX + i] = T(1);
  }

  void initialization(const T* x0, const T* p0_diag) {
    x_.fill(T(0));
    P_.fill(T(0));
    for (int i = 0; i < N_STATE; ++i) {
      x_[i] = x0[i];
      P_[i * N_MAX + i] = p0_diag[i];
    }
    x_[PSI] = wrap_angle(x_[PSI]);
    has_clone_ = false;
  }

  int n() const { return has_clone_ ? N_MAX : N_STATE; }
  bool has_clone() const { return has_clone_; }
  const T* x() const { return x_.data(); }
  const T* P() const { return P_.data(); }  // row stride N_MAX
  T gyro_noise_density() const { return gyro_nd_; }
  T accel_noise_density() const { return accel_nd_; }

  void state(T* out) const {
    for (int i = 0; i < N_STATE; ++i) out[i] = x_[i];
  }
  void covariance(T* out) const {  // 7 x 7 row-major
    for (int i = 0; i < N_STATE; ++i)
      for (int j = 0; j < N_STATE; ++j) out[i * N_STATE + j] = P_[i * N_MAX + j];
  }

  // Propagate by dt seconds with body rates [rad/s] and specific force [m/s^2] (FRD). dt <= 0: nothing.
  void predict(const T* gyro, const T* accel, T dt) {
    if (!(dt > T(0))) return;
    const T psi = x_[PSI], theta = x_[THETA], phi = x_[PHI];
    const T p = gyro[0], q = gyro[1], r = gyro[2];
    const T ct = std::cos(theta), st = std::sin(theta), cp = std::cos(phi), sp = std::sin(phi);
    const T tt = st / ct;
    const T qs_rc = q * sp + r * cp;
    const T qc_rs = q * cp - r * sp;
    const T psi_dot = qs_rc / ct, theta_dot = qc_rs, phi_dot = p + qs_rc * tt;
    const RotDerivs<T> rd = rot_and_derivatives(psi, theta, phi);
    const std::array<T, 3> a = mulv3(rd.R, accel);  // a_NED = R f + g; g enters neither a_N nor a_E
    const std::array<T, 3> dpsi = mulv3(rd.dpsi, accel), dth = mulv3(rd.dth, accel), dph = mulv3(rd.dph, accel);
    std::array<T, N_STATE> xn{x_[PE] + x_[VE] * dt, x_[PN] + x_[VN] * dt, psi + psi_dot * dt, theta + theta_dot * dt,
                              phi + phi_dot * dt, x_[VE] + a[1] * dt, x_[VN] + a[0] * dt};
    // F = I + A dt (A = df/dx of the continuous model)
    std::array<T, N_STATE * N_STATE> F{};
    for (int i = 0; i < N_STATE; ++i) F[i * N_STATE + i] = T(1);
    F[0 * 7 + 5] = dt;
    F[1 * 7 + 6] = dt;
    F[2 * 7 + 3] = (qs_rc * st / (ct * ct)) * dt;
    F[2 * 7 + 4] = (qc_rs / ct) * dt;
    F[3 * 7 + 4] = (-qs_rc) * dt;
    F[4 * 7 + 3] = (qs_rc / (ct * ct)) * dt;
    F[4 * 7 + 4] = T(1) + (qc_rs * tt) * dt;
    F[5 * 7 + 2] = dpsi[1] * dt;
    F[5 * 7 + 3] = dth[1] * dt;
    F[5 * 7 + 4] = dph[1] * dt;
    F[6 * 7 + 2] = dpsi[0] * dt;
    F[6 * 7 + 3] = dth[0] * dt;
    F[6 * 7 + 4] = dph[0] * dt;
    // Q_d: gyro noise through the Euler-rate map E, accel noise through the E, N rows of R
    const T E[9] = {0, sp / ct, cp / ct, 0, cp, -sp, 1, sp * st / ct, cp * st / ct};
    const T gq = gyro_nd_ * gyro_nd_ * dt, aq = accel_nd_ * accel_nd_ * dt;
    const T* Rh0 = &rd.R[3];  // row E
    const T* Rh1 = &rd.R[0];  // row N
    const T* Rh[2] = {Rh0, Rh1};
    xn[PSI] = wrap_angle(xn[PSI]);
    // FP = F P[:7, :n]
    const int n = this->n();
    std::array<T, N_STATE * N_MAX> FP{};
    for (int i = 0; i < N_STATE; ++i)
      for (int j = 0; j < n; ++j) {
        T s = T(0);
        for (int k = 0; k < N_STATE; ++k) s += F[i * 7 + k] * P_[k * N_MAX + j];
        FP[i * N_MAX + j] = s;
      }
    // P[:7, :7] = FP[:, :7] F^T + Q; P[:7, 7:] = F P[:7, 7:] (the clone is static)
    for (int i = 0; i < N_STATE; ++i)
      for (int j = 0; j < N_STATE; ++j) {
        T s = T(0);
        for (int k = 0; k < N_STATE; ++k) s += FP[i * N_MAX + k] * F[j * 7 + k];
        P_[i * N_MAX + j] = s;
      }
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j)
        P_[(2 + i) * N_MAX + 2 + j] += gq * (E[3 * i] * E[3 * j] + E[3 * i + 1] * E[3 * j + 1] + E[3 * i + 2] * E[3 * j + 2]);
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j)
        P_[(5 + i) * N_MAX + 5 + j] += aq * (Rh[i][0] * Rh[j][0] + Rh[i][1] * Rh[j][1] + Rh[i][2] * Rh[j][2]);
    if (has_clone_) {
      for (int i = 0; i < N_STATE; ++i)
        for (int j = N_STATE; j < N_MAX; ++j) {
          P_[i * N_MAX + j] = FP[i * N_MAX + j];
          P_[j * N_MAX + i] = FP[i * N_MAX + j];
        }
    }
    for (int i = 0; i < N_STATE; ++i) x_[i] = xn[i];
    symmetrise(n);
  }

  // --------------------------------------------------------------------------------------- updates
  Record update_gnss(const T* z_en, T sigma_h, const T* lever, T gate, double t = 0.0) {
    Meas m(2);
    if (lever[0] == T(0) && lever[1] == T(0) && lever[2] == T(0)) {
      position_model(m);
    } else {
      const RotDerivs<T> rd = rot_and_derivatives(x_[PSI], x_[THETA], x_[PHI]);
      const std::array<T, 3> arm = mulv3(rd.R, lever), d0 = mulv3(rd.dpsi, lever), d1 = mulv3(rd.dth, lever),
                             d2 = mulv3(rd.dph, lever);
      m.h[0] = x_[PE] + arm[1];
      m.h[1] = x_[PN] + arm[0];
      m.H[0][PE] = T(1);
      m.H[1][PN] = T(1);
      m.H[0][2] = d0[1], m.H[0][3] = d1[1], m.H[0][4] = d2[1];
      m.H[1][2] = d0[0], m.H[1][3] = d1[0], m.H[1][4] = d2[0];
    }
    m.z[0] = z_en[0], m.z[1] = z_en[1];
    m.R[0] = m.R[1] = sigma_h * sigma_h;  // np.eye(2) * sigma_h ** 2
    return update(m, gate, t, Sensor::gnss);
  }

  Record update_position(const T* z_en, const T* sigma_en, T gate, double t = 0.0, Sensor sensor = Sensor::vo_position) {
    Meas m(2);
    position_model(m);
    m.z[0] = z_en[0], m.z[1] = z_en[1];
    m.R[0] = sigma_en[0] * sigma_en[0], m.R[1] = sigma_en[1] * sigma_en[1];
    return update(m, gate, t, sensor);
  }

  // speed along body x, (cos psi V_N + sin psi V_E) / cos theta
  Record update_speed(T speed, T sigma, T gate, double t = 0.0) {
    Meas m(1);
    const T cs = std::cos(x_[PSI]), ss = std::sin(x_[PSI]), ct = std::cos(x_[THETA]), st = std::sin(x_[THETA]);
    const T fwd = cs * x_[VN] + ss * x_[VE];
    m.H[0][2] = (-ss * x_[VN] + cs * x_[VE]) / ct;
    m.H[0][3] = fwd * st / (ct * ct);
    m.H[0][5] = ss / ct;
    m.H[0][6] = cs / ct;
    m.h[0] = fwd / ct;
    m.z[0] = speed;
    m.R[0] = sigma * sigma;
    return update(m, gate, t, Sensor::wheel);
  }

  // horizontal velocity across the heading, -sin psi V_N + cos psi V_E, measured 0 (non-holonomic)
  Record update_lateral(T sigma, T gate, double t = 0.0) {
    Meas m(1);
    const T cs = std::cos(x_[PSI]), ss = std::sin(x_[PSI]);
    m.H[0][2] = -cs * x_[VN] - ss * x_[VE];
    m.H[0][5] = cs;
    m.H[0][6] = -ss;
    m.h[0] = -ss * x_[VN] + cs * x_[VE];
    m.z[0] = T(0);
    m.R[0] = sigma * sigma;
    return update(m, gate, t, Sensor::nonholonomic);
  }

  // reset the covariance of states [begin, end) to variance (decorrelated): recovery after gate lock-out
  void inflate(int begin, int end, const T* variance) {
    const int n = this->n();
    for (int i = begin; i < end; ++i) {
      for (int j = 0; j < n; ++j) P_[i * N_MAX + j] = P_[j * N_MAX + i] = T(0);
    }
    for (int i = begin; i < end; ++i) P_[i * N_MAX + i] = variance[i - begin];
  }

  // start a VO interval: append [P_E, P_N, psi, theta, phi] and its correlations to the state
  void clone() {
    for (int i = 0; i < N_CLONE; ++i) x_[N_STATE + i] = x_[i];
    for (int i = 0; i < N_STATE; ++i)
      for (int j = 0; j < N_CLONE; ++j) {
        P_[i * N_MAX + N_STATE + j] = P_[i * N_MAX + j];
        P_[(N_STATE + j) * N_MAX + i] = P_[j * N_MAX + i];
      }
    for (int i = 0; i < N_CLONE; ++i)
      for (int j = 0; j < N_CLONE; ++j) P_[(N_STATE + i) * N_MAX + N_STATE + j] = P_[i * N_MAX + j];
    has_clone_ = true;
  }

  // metric odometry: east/north displacement since the clone (P - P_clone)
  Record update_displacement(const T* d_en, const T* sigma_en, T gate, double t = 0.0) {
    if (!has_clone_) return refused(t, Sensor::vo_position, REASON_NO_CLONE);
    Meas m(2);
    m.H[0][0] = T(1), m.H[0][N_STATE] = T(-1), m.H[1][1] = T(1), m.H[1][N_STATE + 1] = T(-1);
    m.h[0] = x_[0] - x_[N_STATE];
    m.h[1] = x_[1] - x_[N_STATE + 1];
    m.z[0] = d_en[0], m.z[1] = d_en[1];
    m.R[0] = sigma_en[0] * sigma_en[0], m.R[1] = sigma_en[1] * sigma_en[1];
    return update(m, gate, t, Sensor::vo_position);
  }

  // scale-free VO: body rotation clone->now (3x3 row-major) and the unit direction of the body translation in
  // the clone's body axes (nullptr: none)
  Record update_vo(const T* body_dR, const T* body_dir, T sigma_rot, T sigma_dir, T min_baseline_m, T gate, double t = 0.0) {
    if (!has_clone_) return refused(t, Sensor::vo, REASON_NO_CLONE);
    const T ec0 = x_[9], ec1 = x_[10], ec2 = x_[11];
    const Mat3<T> Rc = euler_zyx_to_rot(ec0, ec1, ec2);
    Mat3<T> dR;
    for (int i = 0; i < 9; ++i) dR[i] = body_dR[i];
    const std::array<T, 3> e_now = rot_to_euler_zyx(mul3(Rc, dR));
    Meas m(3);
    const T ec[3] = {ec0, ec1, ec2};
    for (int i = 0; i < 3; ++i) {
      m.z[i] = wrap_angle(e_now[i] - ec[i]);
      m.h[i] = x_[2 + i] - x_[9 + i];
      m.H[i][2 + i] = T(1);
      m.H[i][9 + i] = T(-1);
      m.R[i] = sigma_rot * sigma_rot;
    }
    m.n_angle = 3;
    const T dE = x_[0] - x_[7], dN = x_[1] - x_[8];
    const T moved = std::hypot(dE, dN);
    if (body_dir != nullptr && moved >= min_baseline_m) {
      const Mat3<T> Rl = euler_zyx_to_rot(T(0), ec1, ec2);  // the clone's level frame
      const std::array<T, 3> level = mulv3(Rl, body_dir);
      if (std::hypot(level[0], level[1]) > T(0.2)) {
        const T r2 = dE * dE + dN * dN;
        m.m = 4;
        m.H[3][0] = dN / r2, m.H[3][1] = -dE / r2, m.H[3][7] = -dN / r2, m.H[3][8] = dE / r2, m.H[3][9] = T(-1);
        m.h[3] = std::atan2(dE, dN) - x_[9];
        m.z[3] = std::atan2(level[1], level[0]);
        m.R[3] = sigma_dir * sigma_dir;
        m.n_angle = 4;
      }
    }
    return update(m, gate, t, Sensor::vo);
  }

  static Record refused(double t, Sensor sensor, std::int32_t reason, std::int32_t dof = 0) {
    Record r{};
    r.t = t;
    r.sensor = sensor;
    r.m = 0;
    r.nis = std::numeric_limits<T>::quiet_NaN();
    r.log_det_s = std::numeric_limits<T>::quiet_NaN();
    r.dof = dof;
    r.accepted = false;
    r.reason = reason;
    return r;
  }

 private:
  struct Meas {  // z, h(x), H (m x n), diagonal R; the first n_angle rows are angles (wrapped innovation)
    explicit Meas(int rows) : m(rows) {}
    int m;
    int n_angle = 0;
    std::array<T, M_MAX> z{}, h{}, R{};
    std::array<std::array<T, N_MAX>, M_MAX> H{};
  };

  void position_model(Meas& m) const {
    m.H[0][PE] = T(1);
    m.H[1][PN] = T(1);
    m.h[0] = x_[PE];
    m.h[1] = x_[PN];
  }

  void symmetrise(int n) {
    for (int i = 0; i < n; ++i)
      for (int j = i + 1; j < n; ++j) {
        const T s = T(0.5) * (P_[i * N_MAX + j] + P_[j * N_MAX + i]);
        P_[i * N_MAX + j] = P_[j * N_MAX + i] = s;
      }
  }

  Record update(const Meas& me, T gate, double t, Sensor sensor) {
    const int n = this->n(), m = me.m;
    Record rec{};
    rec.t = t;
    rec.sensor = sensor;
    rec.m = m;
    rec.dof = m;
    std::array<T, M_MAX> y{};
    for (int i = 0; i < m; ++i) {
      y[i] = me.z[i] - me.h[i];
      if (i < me.n_angle) y[i] = wrap_angle(y[i]);
      rec.innovation[i] = y[i];
    }
    // PHt = P H^T (n x m); S = H PHt + R, symmetrised
    std::array<std::array<T, M_MAX>, N_MAX> PHt{};
    for (int i = 0; i < n; ++i)
      for (int a = 0; a < m; ++a) {
        T s = T(0);
        for (int k = 0; k < n; ++k) s += P_[i * N_MAX + k] * me.H[a][k];
        PHt[i][a] = s;
      }
    std::array<std::array<T, M_MAX>, M_MAX> S{};
    for (int a = 0; a < m; ++a)
      for (int b = 0; b < m; ++b) {
        T s = T(0);
        for (int k = 0; k < n; ++k) s += me.H[a][k] * PHt[k][b];
        S[a][b] = s + (a == b ? me.R[a] : T(0));
      }
    for (int a = 0; a < m; ++a)
      for (int b = a + 1; b < m; ++b) S[a][b] = S[b][a] = T(0.5) * (S[a][b] + S[b][a]);
    // S^-1 [y, H P] in one factorisation (LU, partial pivoting)
    std::array<std::array<T, N_MAX + 1>, M_MAX> B{};
    for (int a = 0; a < m; ++a) {
      B[a][0] = y[a];
      for (int i = 0; i < n; ++i) B[a][1 + i] = PHt[i][a];
    }
    lu_solve(S, B, m, n + 1);
    T nis = T(0), log_det = T(0);
    for (int a = 0; a < m; ++a) nis += y[a] * B[a][0];
    for (int a = 0; a < m; ++a) log_det += std::log(std::fabs(S[a][a]));  // S is now U of the LU: det = prod U_aa
    rec.nis = nis;
    rec.log_det_s = log_det;
    if (!std::isfinite(nis) || nis > gate) {
      rec.accepted = false;
      rec.reason = REASON_NIS;
      return rec;
    }
    // K = (S^-1 H P)^T (n x m)
    for (int i = 0; i < n; ++i) {
      T s = T(0);
      for (int a = 0; a < m; ++a) s += B[a][1 + i] * y[a];
      x_[i] += s;
    }
    x_[PSI] = wrap_angle(x_[PSI]);
    if (has_clone_) x_[9] = wrap_angle(x_[9]);
    // Joseph form P = (I - KH) P (I - KH)^T + K R K^T
    std::array<T, N_MAX * N_MAX> IKH{}, T1{};
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        T s = T(0);
        for (int a = 0; a < m; ++a) s += B[a][1 + i] * me.H[a][j];
        IKH[i * N_MAX + j] = (i == j ? T(1) : T(0)) - s;
      }
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        T s = T(0);
        for (int k = 0; k < n; ++k) s += IKH[i * N_MAX + k] * P_[k * N_MAX + j];
        T1[i * N_MAX + j] = s;
      }
    for (int i = 0; i < n; ++i)
      for (int j = 0; j < n; ++j) {
        T s = T(0);
        for (int k = 0; k < n; ++k) s += T1[i * N_MAX + k] * IKH[j * N_MAX + k];
        T kr = T(0);
        for (int a = 0; a < m; ++a) kr += B[a][1 + i] * me.R[a] * B[a][1 + j];
        P_[i * N_MAX + j] = s + kr;
      }
    symmetrise(n);
    rec.accepted = true;
    rec.reason = REASON_NONE;
    return rec;
  }

  static void lu_solve(std::array<std::array<T, M_MAX>, M_MAX>& A, std::array<std::array<T, N_MAX + 1>, M_MAX>& B, int m,
                       int nrhs) {
    for (int c = 0; c < m; ++c) {
      int piv = c;
      for (int r = c + 1; r < m; ++r)
        if (std::fabs(A[r][c]) > std::fabs(A[piv][c])) piv = r;
      if (piv != c) {
        std::swap(A[piv], A[c]);
        std::swap(B[piv], B[c]);
      }
      for (int r = c + 1; r < m; ++r) {
        const T f = A[r][c] / A[c][c];
        for (int k = c; k < m; ++k) A[r][k] -= f * A[c][k];
        for (int k = 0; k < nrhs; ++k) B[r][k] -= f * B[c][k];
      }
    }
    for (int c = m - 1; c >= 0; --c) {
      for (int k = 0; k < nrhs; ++k) {
        T s = B[c][k];
        for (int j = c + 1; j < m; ++j) s -= A[c][j] * B[j][k];
        B[c][k] = s / A[c][c];
      }
    }
  }

  T gyro_nd_ = T(0), accel_nd_ = T(0);
  std::array<T, N_MAX> x_{};
  std::array<T, N_MAX * N_MAX> P_{};
  bool has_clone_ = false;
};

}  // namespace fusion_rt
