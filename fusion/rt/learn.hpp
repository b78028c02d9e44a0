// What the EKF learns while GNSS is accepted, without new states: the C++ twin of
// fusion/estimation/ekf_learn.py (see its docstring; a test keeps the two equal). A wheel-speed scale (a
// scalar Kalman filter against the speed of the accepted fixes) and a gyro z bias (an integral of the
// heading corrections while GNSS is accepted). Header-only, no allocation; the learning runs in double.
#pragma once

#include <algorithm>
#include <cmath>
#include <limits>

namespace fusion_rt {

constexpr double LEARN_PAIR_MAX_S = 0.2;        // ekf_learn.PAIR_MAX_S
constexpr double LEARN_STEADY_MAX_GAP_S = 1.0;  // ekf_learn.STEADY_MAX_GAP_S
constexpr double LEARN_MIN_SPEED_MPS = 2.0;     // ekf_learn.LEARN_MIN_SPEED_MPS
constexpr double BIAS_MAX_YAW_RATE_RADPS = 0.02;  // ekf_learn.BIAS_MAX_YAW_RATE_RADPS

struct LearnParams {
  bool scale_on = false, bias_on = false;
  double sigma_w = 0.1, sigma_g = 0.1;  // wheel and GNSS speed 1-sigma [m/s]
  double q = 0.0;                       // scale random walk variance per second
  double scale_sigma = 0.0;             // prior 1-sigma of the scale
  double max_accel = 0.5;               // [m/s^2]
  double gate = 0.0;                    // chi-square, 1 dof
  double tau = 10.0, tau_max = 100.0, aided_s = 2.0, bias_max = 3e-3;
};

class EkfLearning {
 public:
  EkfLearning() = default;
  explicit EkfLearning(const LearnParams& p) : p_(p), var_(p.scale_sigma * p.scale_sigma) {}

  bool bias_on() const { return p_.bias_on; }
  double bias() const { return bias_; }
  double scale() const { return scale_; }
  double scale_var() const { return var_; }
  long scale_updates() const { return updates_; }

  // a GNSS fix was accepted (or refused) by the EKF; speed its horizontal speed (NaN = none)
  void gnss(double t, bool accepted, double speed) {
    if (!accepted) return;
    if (t - last_fix_ <= p_.aided_s)
      aided_until_ = t + p_.aided_s;  // the heading held continuously
    else
      aided_since_ = t;  // a new stretch of fixes: the heading converges first
    last_fix_ = t;
    if (!std::isfinite(speed)) return;
    const double dt = t - prev_t_;
    const bool steady = dt > 0.0 && dt <= LEARN_STEADY_MAX_GAP_S && std::fabs(speed - prev_v_) <= p_.max_accel * dt;
    pair_t_ = steady ? t : kNaN;
    pair_v_ = steady ? speed : kNaN;
    prev_t_ = t;
    prev_v_ = speed;
  }

  // the speed and 1-sigma the EKF uses for the wheel sample v at t (sigma: the model's, used without learning)
  void wheel(double t, double v, double sigma, double& v_out, double& sigma_out) {
    if (!p_.scale_on) {
      v_out = v;
      sigma_out = sigma;
      return;
    }
    if (std::isfinite(t_var_) && t > t_var_) var_ += p_.q * (t - t_var_);
    t_var_ = t;
    const double av = std::fabs(v), g = pair_v_, dt = t - pair_t_;
    if (dt >= 0.0 && dt <= LEARN_PAIR_MAX_S && av >= LEARN_MIN_SPEED_MPS && g >= LEARN_MIN_SPEED_MPS) {
      pair_t_ = pair_v_ = kNaN;
      const double z = g / av;
      const double r = (p_.sigma_g * p_.sigma_g + p_.sigma_w * p_.sigma_w) / (av * av);
      const double s = var_ + r, y = z - scale_;
      if (y * y <= p_.gate * s) {
        const double k = var_ / s;
        scale_ += k * y;
        var_ *= 1.0 - k;
        ++updates_;
      }
    }
    v_out = scale_ * v;
    sigma_out = std::hypot(p_.sigma_w, p_.scale_sigma * scale_ * av);
  }

  // an accepted update moved the heading by dpsi [rad] at t; speed the filter's horizontal speed, yaw_rate the
  // body z rate measured [rad/s]
  void correction(double t, double dpsi, double speed, double yaw_rate) {
    const double held = t - aided_since_;
    if (p_.bias_on && t <= aided_until_ && held >= p_.tau && speed >= LEARN_MIN_SPEED_MPS &&
        std::fabs(yaw_rate) <= BIAS_MAX_YAW_RATE_RADPS)
      bias_ = std::min(std::max(bias_ - dpsi / std::min(held, p_.tau_max), -p_.bias_max), p_.bias_max);
  }

 private:
  static constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
  LearnParams p_{};
  double scale_ = 1.0, var_ = 0.0, t_var_ = kNaN, bias_ = 0.0;
  double aided_until_ = -std::numeric_limits<double>::infinity();
  double last_fix_ = -std::numeric_limits<double>::infinity();
  double aided_since_ = std::numeric_limits<double>::infinity();
  double prev_t_ = kNaN, prev_v_ = kNaN, pair_t_ = kNaN, pair_v_ = kNaN;
  long updates_ = 0;
};

}  // namespace fusion_rt
