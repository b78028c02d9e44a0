// Counts heap allocations (malloc/calloc/realloc/aligned and operator new, all of which end in these) made
// by the real-time EKF after initialisation. Built and run by tests/test_ekf_cpp.py:
//   g++ -std=c++17 -O2 -I fusion/rt tests/cpp/ekf_alloc_count.cpp -o ekf_alloc_count && ./ekf_alloc_count
// Prints "<calls> <allocations>" for the stepwise filter and for the batch runner; exit 0.

#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <new>
#include <vector>

#include "ekf.hpp"
#include "runner.hpp"

extern "C" void* __libc_malloc(size_t);
extern "C" void* __libc_calloc(size_t, size_t);
extern "C" void* __libc_realloc(void*, size_t);
extern "C" void* __libc_memalign(size_t, size_t);

static std::atomic<long> g_allocs{0};

extern "C" void* malloc(size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  return __libc_malloc(n);
}
extern "C" void* calloc(size_t a, size_t b) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  return __libc_calloc(a, b);
}
extern "C" void* realloc(void* p, size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  return __libc_realloc(p, n);
}
extern "C" int posix_memalign(void** p, size_t a, size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  *p = __libc_memalign(a, n);
  return *p ? 0 : 12;
}
extern "C" void* aligned_alloc(size_t a, size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  return __libc_memalign(a, n);
}
// operator new is counted by its own replacement too (libstdc++'s calls malloc, but a static build may not)
void* operator new(size_t n) {
  g_allocs.fetch_add(1, std::memory_order_relaxed);
  void* p = __libc_malloc(n ? n : 1);
  if (!p) throw std::bad_alloc();
  return p;
}
void* operator new[](size_t n) { return operator new(n); }
void operator delete(void* p) noexcept { std::free(p); }
void operator delete[](void* p) noexcept { std::free(p); }
void operator delete(void* p, size_t) noexcept { std::free(p); }
void operator delete[](void* p, size_t) noexcept { std::free(p); }

using namespace fusion_rt;

int main() {
  // self-check: the counter sees a std::vector allocation
  const long before_check = g_allocs.load();
  { std::vector<double> v(100); v[3] = 1.0; if (v[3] != 1.0) return 3; }
  if (g_allocs.load() == before_check) { std::puts("counter broken"); return 2; }

  // ---- stepwise filter: every method, clone on and off
  EkfSensorFusion<double> f(0.017, 0.9);
  const double x0[7] = {1, 2, 0.3, 0.01, -0.02, 5, 8}, p0[7] = {4, 4, 0.01, 0.001, 0.001, 0.25, 0.25};
  f.initialization(x0, p0);
  const double lever[3] = {0.5, -0.2, -1.0}, var2[2] = {1.0, 1.0};
  const double dR[9] = {0.99995, -0.01, 0, 0.01, 0.99995, 0, 0, 0, 1}, dir[3] = {0.999, 0.04, 0.0};
  long calls = 0;
  double acc_sum = 0;
  const long a0 = g_allocs.load();
  for (int k = 0; k < 20000; ++k) {
    const double g[3] = {0.001 * std::sin(k * 0.01), 0.002, 0.05 * std::cos(k * 0.003)};
    const double a[3] = {0.3 * std::sin(k * 0.02), 0.1, -9.81};
    f.predict(g, a, 0.01);
    ++calls;
    if (k % 10 == 0) { f.update_lateral(0.3, 15.0, k * 0.01); ++calls; }
    if (k % 50 == 0) { f.update_speed(9.0, 0.2, 10.0, k * 0.01); ++calls; }
    if (k % 100 == 0) {
      const double z[2] = {f.x()[0] + 0.3, f.x()[1] - 0.2};
      acc_sum += f.update_gnss(z, 0.5, lever, 18.4, k * 0.01).nis;
      f.update_position(z, var2, 18.4, k * 0.01);
      calls += 2;
    }
    if (k % 10 == 5) { f.clone(); ++calls; }
    if (k % 10 == 4 && f.has_clone()) {
      f.update_vo(dR, (k % 20 == 4) ? dir : nullptr, 0.003, 0.05, 0.5, 1e9, k * 0.01);
      const double d[2] = {0.5, 0.8};
      f.update_displacement(d, var2, 1e9, k * 0.01);
      calls += 2;
    }
    if (k % 5000 == 4999) { f.inflate(0, 2, var2); f.inflate(5, 7, var2); calls += 2; }
  }
  const long stepwise_allocs = g_allocs.load() - a0;

  // ---- batch runner: allocations at construction only
  const int n = 5000;
  std::vector<double> t(n), gy(3 * n), ac(3 * n);
  for (int k = 0; k < n; ++k) {
    t[k] = k * 0.01;
    gy[3 * k + 2] = 0.05;
    ac[3 * k + 2] = -9.81;
    ac[3 * k] = 0.1;
  }
  std::vector<double> ev_t;
  std::vector<std::int32_t> ev_kind, ev_index;
  std::vector<double> gnss_en, gnss_sigma, gnss_speed;
  std::vector<std::int32_t> gnss_reason;
  for (int i = 0; i < 49; ++i) {
    ev_t.push_back(0.5 + i);
    ev_kind.push_back(EV_GNSS);
    ev_index.push_back(i);
    gnss_en.push_back(1.0 + 5 * i);
    gnss_en.push_back(2.0 + 8 * i);
    gnss_sigma.push_back(0.5);
    gnss_speed.push_back(9.4);
    gnss_reason.push_back(i % 7 == 3 ? REASON_EXTERNAL : 0);
    ev_t.push_back(0.5 + i);
    ev_kind.push_back(EV_NHC);
    ev_index.push_back(0);
  }
  RunnerInputs<double> in{};
  in.imu_t = t.data(), in.gyro = gy.data(), in.accel = ac.data(), in.n_imu = n;
  in.ev_t = ev_t.data(), in.ev_kind = ev_kind.data(), in.ev_index = ev_index.data(), in.n_ev = (std::int64_t)ev_t.size();
  in.gnss_en = gnss_en.data(), in.gnss_sigma = gnss_sigma.data(), in.gnss_reason = gnss_reason.data();
  in.gnss_speed = gnss_speed.data();
  RunnerParams<double> p{};
  p.gyro_nd = 0.017, p.accel_nd = 0.9;
  for (int i = 0; i < 7; ++i) p.x0[i] = x0[i], p.p0_diag[i] = p0[i];
  p.t_init = 0.0, p.k0 = 0, p.max_dt = 0.1, p.out_dt = 0.0, p.max_consecutive_rejections = 10;
  p.reopen_consistent_fixes = 3, p.reopen_sigma = 3.0, p.reopen_velocity_error = 2.0, p.reopen_accel_error = 0.5;
  p.gate_gnss = 18.4, p.gate_wheel = 10, p.gate_nhc = 15, p.gate_vopos = 18.4, p.sigma_lateral = 0.3;
  p.learn.scale_on = p.learn.bias_on = true, p.learn.scale_sigma = 0.02, p.learn.gate = 15;  // learn.hpp too
  Runner<double> r(in, p);
  const long b0 = g_allocs.load();
  bool done = false;
  for (std::int64_t k = 0; !done; k += 100) done = r.run(k + 100);
  const long batch_allocs = g_allocs.load() - b0;
  std::printf("stepwise %ld %ld\n", calls, stepwise_allocs);
  std::printf("batch %zu %ld\n", r.out_t().size() + r.records().size(), batch_allocs);
  return std::isfinite(acc_sum) ? 0 : 4;
}
