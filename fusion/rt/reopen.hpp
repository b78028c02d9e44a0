// The EKF's GNSS gate re-open rule: the C++ twin of fusion/estimation/reopen.py (see its docstring; a test
// keeps the two equal). Header-only, no allocation: the refused fixes sit in a fixed ring.
#pragma once

#include <cmath>
#include <cstdint>

namespace fusion_rt {

template <typename T>
class GnssReopen {
 public:
  static constexpr int kMaxRing = 16;  // reopen_consistent_fixes - 1 is capped at this

  GnssReopen() = default;
  GnssReopen(std::int32_t max_rejections, std::int32_t consistent, T k_sigma, T v_err, T a_err, double t0)
      : max_rej_(max_rejections), k_(k_sigma), v_err_(v_err), a_err_(a_err), last_accepted_(t0) {
    need_ = consistent - 1 > 0 ? consistent - 1 : 0;
    if (need_ > kMaxRing) need_ = kMaxRing;
  }

  bool locked_out() const { return rejected_ >= max_rej_; }
  std::int32_t rejected() const { return rejected_; }
  double last_accepted() const { return last_accepted_; }

  // whether the fix at t (innovation y east/north, per-axis sigma; the filter's position variances) re-opens
  bool decide(double t, T y_e, T y_n, T sigma, T p_ee, T p_nn) const {
    if (rejected_ < max_rej_ || n_ < need_) return false;
    const double dt = t - last_accepted_;
    const double pp = static_cast<double>(p_ee) + static_cast<double>(p_nn);
    const double s2 = static_cast<double>(sigma) * static_cast<double>(sigma);
    const double bound = static_cast<double>(k_) * std::sqrt((pp > 0 ? pp : 0.0) + 2.0 * s2) +
                         static_cast<double>(v_err_) * dt + 0.5 * static_cast<double>(a_err_) * dt * dt;
    if (std::hypot(static_cast<double>(y_e), static_cast<double>(y_n)) > bound) return false;
    for (int j = 0; j < n_; ++j) {
      const Entry& r = ring_[j];
      const double d = std::hypot(static_cast<double>(y_e) - r.e, static_cast<double>(y_n) - r.n);
      if (d > static_cast<double>(k_) * std::sqrt(s2 + r.s * r.s) + static_cast<double>(v_err_) * std::fabs(t - r.t))
        return false;
    }
    return true;
  }

  // the fix at t was accepted or refused by the gate
  void result(double t, bool accepted, T y_e, T y_n, T sigma) {
    if (accepted) {
      rejected_ = 0;
      last_accepted_ = t;
      n_ = 0;
      head_ = 0;
      return;
    }
    ++rejected_;
    if (need_ == 0) return;
    ring_[head_] = Entry{t, static_cast<double>(y_e), static_cast<double>(y_n), static_cast<double>(sigma)};
    head_ = (head_ + 1) % need_;
    if (n_ < need_) ++n_;
  }

 private:
  struct Entry {
    double t, e, n, s;
  };
  std::int32_t max_rej_ = 10, need_ = 2, rejected_ = 0;
  T k_ = T(3), v_err_ = T(2), a_err_ = T(0.5);
  double last_accepted_ = 0.0;
  Entry ring_[kMaxRing] = {};
  int n_ = 0, head_ = 0;
};

}  // namespace fusion_rt
