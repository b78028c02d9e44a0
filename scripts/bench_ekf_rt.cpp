// C++ timing loop of scripts/bench.py ekf_cpp: the real-time EKF (fusion/rt/ekf.hpp, double and float) and a
// plain C++ peer (the same model written the straightforward way, the C++ counterpart of bench.py's
// _NumpyEkf: dense F, F P F^T + Q, K = P H^T S^-1 with the 2x2 inverse, P = (I - K H) P; no Joseph form, no
// symmetrisation, no gate). Prints "name ns_per_call" lines. Built by the bench with g++ -O2.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <vector>

#include "ekf.hpp"

using namespace fusion_rt;
using Clock = std::chrono::steady_clock;

static volatile double g_sink = 0;

template <typename F>
double best_ns(F&& fn, int n, int repeat = 5) {
  double best = 1e300;
  for (int r = 0; r < repeat; ++r) {
    const auto t0 = Clock::now();
    fn();
    const double ns = std::chrono::duration<double, std::nano>(Clock::now() - t0).count() / n;
    if (ns < best) best = ns;
  }
  return best;
}

struct PlainEkf {  // straightforward peer
  double x[7] = {0, 0, 0.3, 0.01, 0.02, 5, 3}, P[7][7] = {}, g, a;
  PlainEkf(double g_, double a_) : g(g_), a(a_) { for (int i = 0; i < 7; ++i) P[i][i] = 1; }
  void predict(const double* w, const double* f, double dt) {
    const double psi = x[2], th = x[3], ph = x[4];
    const double cs = std::cos(psi), ss = std::sin(psi), ct = std::cos(th), st = std::sin(th), cp = std::cos(ph), sp = std::sin(ph);
    const double R[3][3] = {{cs * ct, cs * st * sp - ss * cp, cs * st * cp + ss * sp},
                            {ss * ct, ss * st * sp + cs * cp, ss * st * cp - cs * sp},
                            {-st, ct * sp, ct * cp}};
    double acc[3];
    for (int i = 0; i < 3; ++i) acc[i] = R[i][0] * f[0] + R[i][1] * f[1] + R[i][2] * f[2];
    const double qs = w[1] * sp + w[2] * cp, qc = w[1] * cp - w[2] * sp;
    double F[7][7] = {};
    for (int i = 0; i < 7; ++i) F[i][i] = 1;
    F[0][5] = F[1][6] = dt;
    F[2][3] = qs * st / (ct * ct) * dt; F[2][4] = qc / ct * dt; F[3][4] = -qs * dt;
    F[4][3] = qs / (ct * ct) * dt; F[4][4] += qc * st / ct * dt;
    // d a / d angles, numerically the same terms as ekf.hpp (written out)
    const double dpsi[2] = {-ss * ct * f[0] + (-ss * st * sp - cs * cp) * f[1] + (-ss * st * cp + cs * sp) * f[2],
                            cs * ct * f[0] + (cs * st * sp - ss * cp) * f[1] + (cs * st * cp + ss * sp) * f[2]};
    const double dth[2] = {-cs * st * f[0] + cs * ct * sp * f[1] + cs * ct * cp * f[2],
                           -ss * st * f[0] + ss * ct * sp * f[1] + ss * ct * cp * f[2]};
    const double dph[2] = {(cs * st * cp + ss * sp) * f[1] + (-cs * st * sp + ss * cp) * f[2],
                           (ss * st * cp - cs * sp) * f[1] + (-ss * st * sp - cs * cp) * f[2]};
    F[5][2] = dpsi[1] * dt; F[5][3] = dth[1] * dt; F[5][4] = dph[1] * dt;
    F[6][2] = dpsi[0] * dt; F[6][3] = dth[0] * dt; F[6][4] = dph[0] * dt;
    double xn[7] = {x[0] + x[5] * dt, x[1] + x[6] * dt, psi + qs / ct * dt, th + qc * dt, ph + (w[0] + qs * st / ct) * dt,
                    x[5] + acc[1] * dt, x[6] + acc[0] * dt};
    double FP[7][7], Pn[7][7];
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < 7; ++j) { double s = 0; for (int k = 0; k < 7; ++k) s += F[i][k] * P[k][j]; FP[i][j] = s; }
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < 7; ++j) { double s = 0; for (int k = 0; k < 7; ++k) s += FP[i][k] * F[j][k]; Pn[i][j] = s; }
    const double E[3][3] = {{0, sp / ct, cp / ct}, {0, cp, -sp}, {1, sp * st / ct, cp * st / ct}};
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) Pn[2 + i][2 + j] += g * g * dt * (E[i][0] * E[j][0] + E[i][1] * E[j][1] + E[i][2] * E[j][2]);
    const int rows[2] = {1, 0};
    for (int i = 0; i < 2; ++i)
      for (int j = 0; j < 2; ++j)
        Pn[5 + i][5 + j] += a * a * dt * (R[rows[i]][0] * R[rows[j]][0] + R[rows[i]][1] * R[rows[j]][1] + R[rows[i]][2] * R[rows[j]][2]);
    for (int i = 0; i < 7; ++i) { x[i] = xn[i]; for (int j = 0; j < 7; ++j) P[i][j] = Pn[i][j]; }
  }
  void update(const double* z, double sigma) {
    const double S00 = P[0][0] + sigma * sigma, S01 = P[0][1], S10 = P[1][0], S11 = P[1][1] + sigma * sigma;
    const double det = S00 * S11 - S01 * S10;
    const double Si[2][2] = {{S11 / det, -S01 / det}, {-S10 / det, S00 / det}};
    double K[7][2];
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < 2; ++j) K[i][j] = P[i][0] * Si[0][j] + P[i][1] * Si[1][j];
    const double y[2] = {z[0] - x[0], z[1] - x[1]};
    for (int i = 0; i < 7; ++i) x[i] += K[i][0] * y[0] + K[i][1] * y[1];
    double Pn[7][7];
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < 7; ++j) Pn[i][j] = P[i][j] - K[i][0] * P[0][j] - K[i][1] * P[1][j];
    for (int i = 0; i < 7; ++i) for (int j = 0; j < 7; ++j) P[i][j] = Pn[i][j];
  }
};

template <typename T>
void bench_rt(const char* tag, int n, const std::vector<double>& w, const std::vector<double>& f,
              const std::vector<double>& z) {
  std::vector<T> wt(w.begin(), w.end()), ft(f.begin(), f.end()), zt(z.begin(), z.end());
  const T x0[7] = {0, 0, T(0.3), T(0.01), T(0.02), 5, 3}, p0[7] = {1, 1, 1, 1, 1, 1, 1};
  const T lever0[3] = {0, 0, 0}, lever[3] = {T(0.5), T(-0.2), T(-1.0)};
  const T inf = std::numeric_limits<T>::infinity();
  EkfSensorFusion<T> e(T(1e-3), T(1e-2));
  e.initialization(x0, p0);
  std::printf("%s_predict %.1f\n", tag, best_ns([&] { for (int k = 0; k < n; ++k) e.predict(&wt[3 * k], &ft[3 * k], T(0.01)); }, n));
  e.initialization(x0, p0);
  std::printf("%s_gnss %.1f\n", tag, best_ns([&] { for (int k = 0; k < n; ++k) g_sink = e.update_gnss(&zt[2 * k], T(1), lever0, inf).nis; }, n));
  e.initialization(x0, p0);
  std::printf("%s_gnss_lever %.1f\n", tag, best_ns([&] { for (int k = 0; k < n; ++k) g_sink = e.update_gnss(&zt[2 * k], T(1), lever, inf).nis; }, n));
  e.initialization(x0, p0);
  e.clone();
  std::printf("%s_predict_clone %.1f\n", tag, best_ns([&] { for (int k = 0; k < n; ++k) e.predict(&wt[3 * k], &ft[3 * k], T(0.01)); }, n));
  std::printf("%s_gnss_clone %.1f\n", tag, best_ns([&] { for (int k = 0; k < n; ++k) g_sink = e.update_gnss(&zt[2 * k], T(1), lever0, inf).nis; }, n));
  g_sink = e.x()[0];
}

int main() {
  const int n = 20000;
  std::vector<double> w(3 * n), f(3 * n), z(2 * n);
  unsigned s = 1;
  auto rnd = [&] { s = s * 1664525u + 1013904223u; return (s >> 8) / double(1 << 24) - 0.5; };
  for (int k = 0; k < n; ++k) {
    for (int j = 0; j < 3; ++j) w[3 * k + j] = 0.2 * rnd(), f[3 * k + j] = 2.0 * rnd();
    f[3 * k + 2] -= 9.81;
    z[2 * k] = 2 * rnd(), z[2 * k + 1] = 2 * rnd();
  }
  bench_rt<double>("double", n, w, f, z);
  bench_rt<float>("float", n, w, f, z);
  PlainEkf p(1e-3, 1e-2);
  std::printf("plain_predict %.1f\n", best_ns([&] { for (int k = 0; k < n; ++k) p.predict(&w[3 * k], &f[3 * k], 0.01); }, n));
  std::printf("plain_gnss %.1f\n", best_ns([&] { for (int k = 0; k < n; ++k) p.update(&z[2 * k], 1.0); }, n));
  g_sink = p.x[0];
  return 0;
}
