// The batch driver of fusion/estimation/ekf_runner.py in C++: the same multi-rate loop over the IMU samples
// and the time-sorted event list that ekf_runner._events builds (each measurement applied at its own time,
// predictions bridged in steps of max_dt). All input arrays belong to the caller; every output buffer is
// reserved at construction, so run() does not allocate.
#pragma once

#include <cstdint>
#include <vector>

#include "ekf.hpp"
#include "learn.hpp"
#include "reopen.hpp"

namespace fusion_rt {

// event kinds, in ekf_runner.py's order (_GNSS, _WHEEL, _NHC, _VOPOS, _VO, _CLONE, _DISP, _DCLONE)
enum EventKind : std::int32_t { EV_GNSS = 0, EV_WHEEL, EV_NHC, EV_VOPOS, EV_VO, EV_CLONE, EV_DISP, EV_DCLONE };

template <typename T>
struct RunnerInputs {
  // IMU (pre-processed, FRD): n_imu stamps, gyro and accel (n_imu x 3)
  const double* imu_t = nullptr;
  const T* gyro = nullptr;
  const T* accel = nullptr;
  std::int64_t n_imu = 0;
  // events, sorted by (t, kind, index)
  const double* ev_t = nullptr;
  const std::int32_t* ev_kind = nullptr;
  const std::int32_t* ev_index = nullptr;
  std::int64_t n_ev = 0;
  // GNSS: east/north of the antenna (n x 2), horizontal sigma, condition code (0 usable, else an external reason)
  const T* gnss_en = nullptr;
  const T* gnss_sigma = nullptr;
  const std::int32_t* gnss_reason = nullptr;
  const T* gnss_speed = nullptr;  // horizontal speed (NaN = none): the wheel-scale learning (learn.hpp)
  // wheel: speed and its sigma per sample
  const T* wheel_speed = nullptr;
  const T* wheel_sigma = nullptr;
  // metric VO position fixes: east/north and their sigmas (n x 2)
  const T* vopos_en = nullptr;
  const T* vopos_sigma = nullptr;
  // camera VO: body rotation (n x 9), direction (n x 3), has_direction, condition code, interval start, gate
  const T* vo_dR = nullptr;
  const T* vo_dir = nullptr;
  const std::uint8_t* vo_has_dir = nullptr;
  const std::int32_t* vo_reason = nullptr;
  const double* vo_t0 = nullptr;
  const T* vo_gate = nullptr;
  // VO displacements: east/north (n x 2), sigmas (n x 2), interval start
  const T* disp_en = nullptr;
  const T* disp_sigma = nullptr;
  const double* disp_t0 = nullptr;
};

template <typename T>
struct RunnerParams {
  T gyro_nd, accel_nd;
  std::array<T, 7> x0, p0_diag;
  double t_init;
  std::int64_t k0;  // IMU index of the start (may be -1)
  double max_dt, out_dt;
  std::int32_t max_consecutive_rejections;
  std::int32_t reopen_consistent_fixes;  // the gate re-open rule (reopen.hpp)
  T reopen_sigma, reopen_velocity_error, reopen_accel_error;
  T gate_gnss, gate_wheel, gate_nhc, gate_vopos;
  std::array<T, 3> lever;
  T sigma_lateral, sigma_rot, sigma_dir, min_baseline;
  LearnParams learn;  // the wheel-speed scale and gyro z bias (learn.hpp)
};

template <typename T>
class Runner {
 public:
  Runner(const RunnerInputs<T>& in, const RunnerParams<T>& p) : in_(in), p_(p), ekf_(p.gyro_nd, p.accel_nd) {
    ekf_.initialization(p.x0.data(), p.p0_diag.data());
    t_now_ = p.t_init;
    k_ = p.k0 > 0 ? p.k0 : 0;
    learn_ = EkfLearning(p.learn);
    reopen_ = GnssReopen<T>(p.max_consecutive_rejections, p.reopen_consistent_fixes, p.reopen_sigma,
                            p.reopen_velocity_error, p.reopen_accel_error, p.t_init);
    const std::int64_t steps = in.n_imu > k_ ? in.n_imu - k_ : 1;
    out_t_.reserve(steps);
    out_x_.reserve(steps * N_STATE);
    out_P_.reserve(steps * N_STATE * N_STATE);
    records_.reserve(in.n_ev > 0 ? in.n_ev : 1);
    lockouts_.reserve(in.n_ev > 0 ? in.n_ev : 1);
  }

  // process IMU intervals up to (excluding) index k_stop - 1; returns true when the data is exhausted
  bool run(std::int64_t k_stop) {
    const std::int64_t k_end = in_.n_imu - 1;
    if (k_stop > k_end) k_stop = k_end;
    for (; k_ < k_stop; ++k_) {
      const double t_next = in_.imu_t[k_ + 1];
      while (e_ < in_.n_ev && in_.ev_t[e_] <= t_next) {
        const double t_ev = in_.ev_t[e_];
        advance(t_ev, k_);
        apply(in_.ev_kind[e_], in_.ev_index[e_], t_ev);
        ++e_;
      }
      advance(t_next, k_);
      if (t_now_ - last_out_ >= p_.out_dt - 1e-9) {
        out_t_.push_back(t_now_);
        const std::size_t ox = out_x_.size(), oP = out_P_.size();
        out_x_.resize(ox + N_STATE);
        out_P_.resize(oP + N_STATE * N_STATE);
        ekf_.state(&out_x_[ox]);
        ekf_.covariance(&out_P_[oP]);
        last_out_ = t_now_;
      }
    }
    return k_ >= k_end;
  }

  std::int64_t k() const { return k_; }
  std::int64_t k_begin() const { return p_.k0 > 0 ? p_.k0 : 0; }
  const EkfSensorFusion<T>& ekf() const { return ekf_; }
  const EkfLearning& learning() const { return learn_; }
  const std::vector<double>& out_t() const { return out_t_; }
  const std::vector<T>& out_x() const { return out_x_; }
  const std::vector<T>& out_P() const { return out_P_; }
  const std::vector<UpdateRecord<T>>& records() const { return records_; }
  // (time, fixes refused in a row) of each gate lock-out recovery
  const std::vector<std::pair<double, std::int32_t>>& lockouts() const { return lockouts_; }

 private:
  void advance(double t_to, std::int64_t k) {
    while (t_now_ < t_to - 1e-12) {
      const double dt = (t_to - t_now_) < p_.max_dt ? (t_to - t_now_) : p_.max_dt;
      const T* g = in_.gyro + 3 * k;
      const double b = learn_.bias();
      const T gyro[3] = {g[0], g[1], b == 0.0 ? g[2] : static_cast<T>(static_cast<double>(g[2]) - b)};
      ekf_.predict(gyro, in_.accel + 3 * k, static_cast<T>(dt));
      t_now_ += dt;
    }
  }

  void push(const UpdateRecord<T>& r) { records_.push_back(r); }

  // one event; an accepted update's heading correction feeds the gyro z bias estimate (learn.hpp)
  void apply(std::int32_t kind, std::int32_t i, double t) {
    const std::size_t n = records_.size();
    const double psi0 = learn_.bias_on() ? static_cast<double>(ekf_.x()[PSI]) : 0.0;
    reopened_ = false;
    apply_one(kind, i, t);
    if (learn_.bias_on() && records_.size() > n && records_.back().accepted && !reopened_) {
      const T* x = ekf_.x();
      learn_.correction(t, wrap_angle<double>(static_cast<double>(x[PSI]) - psi0),
                        std::hypot(static_cast<double>(x[VE]), static_cast<double>(x[VN])),
                        static_cast<double>(in_.gyro[3 * k_ + 2]));
    }
  }

  void apply_one(std::int32_t kind, std::int32_t i, double t) {
    switch (kind) {
      case EV_GNSS: {
        if (in_.gnss_reason[i] != 0) {
          push(EkfSensorFusion<T>::refused(t, Sensor::gnss, in_.gnss_reason[i], 2));
          return;
        }
        const T* z = in_.gnss_en + 2 * i;
        const T sigma = in_.gnss_sigma[i];
        T gate = p_.gate_gnss;
        const T* x = ekf_.x();
        const T y[2] = {z[0] - x[PE], z[1] - x[PN]};
        if (reopen_.locked_out()) {
          T P[N_STATE * N_STATE];
          ekf_.covariance(P);
          if (reopen_.decide(t, y[0], y[1], sigma, P[0], P[N_STATE + 1])) {
            // gate lock-out: re-open position and velocity to the innovation and accept this fix
            const T vp[2] = {y[0] * y[0] + sigma * sigma, y[1] * y[1] + sigma * sigma};
            ekf_.inflate(0, 2, vp);
            const double since = t - reopen_.last_accepted();
            const double span = since > 1.0 ? since : 1.0;
            const T sp = static_cast<T>(span);
            const T vv[2] = {(y[0] / sp) * (y[0] / sp) + T(4), (y[1] / sp) * (y[1] / sp) + T(4)};
            ekf_.inflate(5, 7, vv);
            gate = std::numeric_limits<T>::infinity();
            lockouts_.emplace_back(t, reopen_.rejected());
            reopened_ = true;
          }
        }
        const UpdateRecord<T> rec = ekf_.update_gnss(z, sigma, p_.lever.data(), gate, t);
        reopen_.result(t, rec.accepted, y[0], y[1], sigma);
        learn_.gnss(t, rec.accepted, static_cast<double>(in_.gnss_speed[i]));
        push(rec);
        return;
      }
      case EV_WHEEL: {
        double v, sigma;
        learn_.wheel(t, static_cast<double>(in_.wheel_speed[i]), static_cast<double>(in_.wheel_sigma[i]), v, sigma);
        push(ekf_.update_speed(static_cast<T>(v), static_cast<T>(sigma), p_.gate_wheel, t));
        return;
      }
      case EV_NHC:
        push(ekf_.update_lateral(p_.sigma_lateral, p_.gate_nhc, t));
        return;
      case EV_VOPOS:
        push(ekf_.update_position(in_.vopos_en + 2 * i, in_.vopos_sigma + 2 * i, p_.gate_vopos, t));
        return;
      case EV_CLONE:
      case EV_DCLONE:
        ekf_.clone();
        clone_t_ = t;
        has_clone_t_ = true;
        return;
      case EV_DISP:
        if (!has_clone_t_ || std::fabs(clone_t_ - in_.disp_t0[i]) > 1e-6) {
          push(EkfSensorFusion<T>::refused(t, Sensor::vo_position, REASON_NO_CLONE));
        } else {
          push(ekf_.update_displacement(in_.disp_en + 2 * i, in_.disp_sigma + 2 * i, p_.gate_vopos, t));
        }
        return;
      case EV_VO:
        if (in_.vo_reason[i] != 0) {
          push(EkfSensorFusion<T>::refused(t, Sensor::vo, in_.vo_reason[i]));
        } else if (!has_clone_t_ || std::fabs(clone_t_ - in_.vo_t0[i]) > 1e-6) {
          push(EkfSensorFusion<T>::refused(t, Sensor::vo, REASON_NO_CLONE));
        } else {
          push(ekf_.update_vo(in_.vo_dR + 9 * i, in_.vo_has_dir[i] ? in_.vo_dir + 3 * i : nullptr, p_.sigma_rot,
                              p_.sigma_dir, p_.min_baseline, in_.vo_gate[i], t));
        }
        return;
      default:
        return;
    }
  }

  RunnerInputs<T> in_;
  RunnerParams<T> p_;
  EkfSensorFusion<T> ekf_;
  double t_now_ = 0.0, last_out_ = -std::numeric_limits<double>::infinity(), clone_t_ = 0.0;
  bool has_clone_t_ = false, reopened_ = false;
  EkfLearning learn_;
  std::int64_t k_ = 0, e_ = 0;
  GnssReopen<T> reopen_;
  std::vector<double> out_t_;
  std::vector<T> out_x_, out_P_;
  std::vector<UpdateRecord<T>> records_;
  std::vector<std::pair<double, std::int32_t>> lockouts_;
};

}  // namespace fusion_rt
