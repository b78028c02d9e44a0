// Replay a dataset folder's IMU and GNSS files through the C ABI of the real-time EKF (fusion/rt/ekf_c.h) and
// print the trajectory as CSV: t, P_E, P_N, psi, theta, phi, V_E, V_N (one row per IMU sample).
//
//   python -m fusion.tools.rt_params DATASET params.txt --config CONFIG.yaml   # every number, from Python
//   replay params.txt > trajectory.csv
//
// The loop is ekf_runner.py's (each fix applied at its own time, predictions bridged in steps of max_dt, the
// non-holonomic constraint at its rate, the gate lock-out recovery); the filter runs in a static buffer.
// The reading and geodesy here are the example's only, not part of the embedded core. Bad input: one line
// on stderr naming file, line and field, exit code 1.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <limits>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include "../ekf_c.h"
#include "../learn.hpp"
#include "../reopen.hpp"

namespace {

[[noreturn]] void fail(const std::string& msg) {
  std::fprintf(stderr, "error: %s\n", msg.c_str());
  std::exit(1);
}

std::map<std::string, std::string> read_params(const std::string& path) {
  std::ifstream f(path);
  if (!f) fail(path + ": cannot open");
  std::map<std::string, std::string> out;
  std::string line;
  for (int no = 1; std::getline(f, line); ++no) {
    if (line.empty() || line[0] == '#') continue;
    const auto eq = line.find(" = ");
    if (eq == std::string::npos) fail(path + ":" + std::to_string(no) + ": expected 'key = value'");
    out[line.substr(0, eq)] = line.substr(eq + 3);
  }
  return out;
}

struct Params {
  std::map<std::string, std::string> kv;
  std::string path;
  const std::string& str(const std::string& k) const {
    auto it = kv.find(k);
    if (it == kv.end()) fail(path + ": missing '" + k + "'");
    return it->second;
  }
  std::vector<double> nums(const std::string& k, std::size_t n) const {
    std::istringstream s(str(k));
    std::vector<double> v;
    double x;
    while (s >> x) v.push_back(x);
    if (v.size() != n) fail(path + ": '" + k + "' needs " + std::to_string(n) + " numbers");
    return v;
  }
  double num(const std::string& k) const { return nums(k, 1)[0]; }
};

// CSV with a header: the named columns of every row (a missing column or a bad number is an error)
std::vector<std::vector<double>> read_csv(const std::string& path, const std::vector<std::string>& cols) {
  std::ifstream f(path);
  if (!f) fail(path + ": cannot open");
  std::string line;
  if (!std::getline(f, line)) fail(path + ":1: empty file");
  std::vector<std::string> header;
  {
    std::stringstream s(line);
    std::string c;
    while (std::getline(s, c, ',')) header.push_back(c);
  }
  std::vector<int> idx;
  for (const auto& c : cols) {
    int k = -1;
    for (std::size_t i = 0; i < header.size(); ++i)
      if (header[i] == c) k = static_cast<int>(i);
    if (k < 0) fail(path + ":1: no column '" + c + "'");
    idx.push_back(k);
  }
  std::vector<std::vector<double>> rows;
  std::vector<std::string> cells;
  for (int no = 2; std::getline(f, line); ++no) {
    if (line.empty()) continue;
    cells.clear();
    std::stringstream s(line);
    std::string c;
    while (std::getline(s, c, ',')) cells.push_back(c);
    std::vector<double> r;
    for (std::size_t j = 0; j < idx.size(); ++j) {
      if (static_cast<std::size_t>(idx[j]) >= cells.size()) fail(path + ":" + std::to_string(no) + ": field " + cols[j] + ": missing");
      char* end = nullptr;
      const double v = std::strtod(cells[idx[j]].c_str(), &end);
      if (end == cells[idx[j]].c_str() || *end != '\0' || !std::isfinite(v))
        fail(path + ":" + std::to_string(no) + ": field " + cols[j] + ": not a number '" + cells[idx[j]] + "'");
      r.push_back(v);
    }
    rows.push_back(r);
  }
  return rows;
}

// WGS84 geodetic -> ECEF -> local NED about the datum (as pymap3d.geodetic2ned)
void ecef(double lat, double lon, double alt, double out[3]) {
  const double a = 6378137.0, f = 1.0 / 298.257223563, e2 = f * (2.0 - f);
  const double sl = std::sin(lat), cl = std::cos(lat);
  const double N = a / std::sqrt(1.0 - e2 * sl * sl);
  out[0] = (N + alt) * cl * std::cos(lon);
  out[1] = (N + alt) * cl * std::sin(lon);
  out[2] = (N * (1.0 - e2) + alt) * sl;
}

void geodetic_to_en(double lat_deg, double lon_deg, double alt, const double datum[3], double en[2]) {
  const double d2r = 3.14159265358979323846 / 180.0;
  double p[3], p0[3];
  ecef(lat_deg * d2r, lon_deg * d2r, alt, p);
  ecef(datum[0] * d2r, datum[1] * d2r, datum[2], p0);
  const double dx = p[0] - p0[0], dy = p[1] - p0[1], dz = p[2] - p0[2];
  const double lat0 = datum[0] * d2r, lon0 = datum[1] * d2r;
  en[0] = -std::sin(lon0) * dx + std::cos(lon0) * dy;
  en[1] = -std::sin(lat0) * std::cos(lon0) * dx - std::sin(lat0) * std::sin(lon0) * dy + std::cos(lat0) * dz;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: replay PARAMS_FILE  (written by python -m fusion.tools.rt_params)\n");
    return 2;
  }
  Params P{read_params(argv[1]), argv[1]};
  const auto imu = read_csv(P.str("imu_csv"), {"t", "ax", "ay", "az", "gx", "gy", "gz"});
  const auto gnss = read_csv(P.str("gnss_csv"), {"t", "lat_deg", "lon_deg", "alt_m"});
  if (imu.size() < 2) fail(P.str("imu_csv") + ": fewer than 2 samples");
  const double accel_scale = P.num("accel_scale"), gyro_scale = P.num("gyro_scale");
  const double datum[3] = {P.num("datum_lat_deg"), P.num("datum_lon_deg"), P.num("datum_alt_m")};
  const double t_init = P.num("t_init"), max_dt = P.num("max_dt_s");
  const double sigma_h = P.num("gnss_sigma_h"), gate_gnss = P.num("gnss_gate");
  fusion_rt::GnssReopen<double> reopen(static_cast<std::int32_t>(P.num("max_consecutive_rejections")),
                                       static_cast<std::int32_t>(P.num("reopen_consistent_fixes")),
                                       P.num("reopen_sigma"), P.num("reopen_velocity_error"),
                                       P.num("reopen_accel_error"), P.num("t_init"));
  const auto lever = P.nums("lever", 3), x0 = P.nums("x0", 7), p0 = P.nums("p0_diag", 7);
  // the gyro z bias learnt from the heading corrections (fusion/rt/learn.hpp; no wheel speed here, so no scale)
  fusion_rt::LearnParams lp;
  lp.bias_on = P.num("learn_bias_on") != 0.0;
  lp.tau = P.num("learn_tau");
  lp.tau_max = P.num("learn_tau_max");
  lp.aided_s = P.num("learn_aided_s");
  lp.bias_max = P.num("learn_bias_max");
  fusion_rt::EkfLearning learn(lp);
  const bool nhc = P.num("nhc_enabled") != 0.0;
  const double nhc_step = 1.0 / P.num("nhc_rate_hz"), nhc_sigma = P.num("nhc_sigma"), nhc_gate = P.num("nhc_gate");

  // events: GNSS fixes after the start, NHC on its grid (as ekf_runner._events), merged by (time, kind)
  struct Ev { double t; int kind; std::size_t i; };
  std::vector<Ev> ev;
  for (std::size_t i = 0; i < gnss.size(); ++i)
    if (gnss[i][0] > t_init) ev.push_back({gnss[i][0], 0, i});
  if (nhc) {
    const double t_end = imu.back()[0], start = t_init + nhc_step;
    for (std::size_t j = 0; start + static_cast<double>(j) * nhc_step < t_end; ++j)
      ev.push_back({start + static_cast<double>(j) * nhc_step, 2, 0});
  }
  std::sort(ev.begin(), ev.end(), [](const Ev& a, const Ev& b) {
    return a.t < b.t || (a.t == b.t && (a.kind < b.kind || (a.kind == b.kind && a.i < b.i)));
  });

  alignas(16) static unsigned char storage[4096];
  if (fusion_ekf_storage_size() > sizeof(storage) || fusion_ekf_storage_align() > 16) fail("EKF storage too small");
  fusion_ekf* f = fusion_ekf_create(storage, P.num("gyro_nd"), P.num("accel_nd"));
  fusion_ekf_initialization(f, x0.data(), p0.data());

  std::size_t k = 0;
  while (k + 1 < imu.size() && imu[k + 1][0] <= t_init) ++k;  // searchsorted(t, t_init, 'right') - 1
  double t_now = t_init;
  std::size_t e = 0;
  double gyro[3], acc[3], x[7];
  auto advance = [&](double t_to) {
    while (t_now < t_to - 1e-12) {
      const double dt = std::min(t_to - t_now, max_dt);
      const double g[3] = {gyro[0], gyro[1], learn.bias() == 0.0 ? gyro[2] : gyro[2] - learn.bias()};
      fusion_ekf_predict(f, g, acc, dt);
      t_now += dt;
    }
  };
  std::printf("t,P_E,P_N,psi,theta,phi,V_E,V_N\n");
  for (; k + 1 < imu.size(); ++k) {
    for (int j = 0; j < 3; ++j) acc[j] = imu[k][1 + j] * accel_scale, gyro[j] = imu[k][4 + j] * gyro_scale;
    const double t_next = imu[k + 1][0];
    for (; e < ev.size() && ev[e].t <= t_next; ++e) {
      advance(ev[e].t);
      fusion_ekf_state(f, x);
      const double psi0 = x[2];
      // an accepted update's heading correction feeds the gyro z bias (not the update that re-opens the gate)
      auto learn_from = [&](const fusion_ekf_record& r, bool reopened) {
        if (!learn.bias_on() || r.accepted == 0 || reopened) return;
        fusion_ekf_state(f, x);
        learn.correction(ev[e].t, fusion_ekf_wrap_angle(x[2] - psi0), std::hypot(x[5], x[6]), gyro[2]);
      };
      if (ev[e].kind == 2) {
        learn_from(fusion_ekf_update_lateral(f, nhc_sigma, nhc_gate, ev[e].t), false);
        continue;
      }
      const auto& g = gnss[ev[e].i];
      double z[2];
      geodetic_to_en(g[1], g[2], g[3], datum, z);
      double gate = gate_gnss;
      bool reopened = false;
      const double y[2] = {z[0] - x[0], z[1] - x[1]};
      if (reopen.locked_out()) {
        double Pc[49];
        fusion_ekf_covariance(f, Pc);
        if (reopen.decide(ev[e].t, y[0], y[1], sigma_h, Pc[0], Pc[8])) {
          // gate lock-out: re-open position and velocity, accept this fix (fusion/rt/reopen.hpp)
          const double span = std::max(ev[e].t - reopen.last_accepted(), 1.0);
          const double vp[2] = {y[0] * y[0] + sigma_h * sigma_h, y[1] * y[1] + sigma_h * sigma_h};
          const double vv[2] = {(y[0] / span) * (y[0] / span) + 4.0, (y[1] / span) * (y[1] / span) + 4.0};
          fusion_ekf_inflate(f, 0, 2, vp);
          fusion_ekf_inflate(f, 5, 7, vv);
          gate = std::numeric_limits<double>::infinity();
          reopened = true;
          std::fprintf(stderr, "t=%.2f: %d GNSS fixes refused in a row, covariance re-opened\n", ev[e].t,
                       reopen.rejected());
        }
      }
      const fusion_ekf_record r = fusion_ekf_update_gnss(f, z, sigma_h, lever.data(), gate, ev[e].t);
      reopen.result(ev[e].t, r.accepted != 0, y[0], y[1], sigma_h);
      learn.gnss(ev[e].t, r.accepted != 0, std::numeric_limits<double>::quiet_NaN());
      learn_from(r, reopened);
    }
    advance(t_next);
    fusion_ekf_state(f, x);
    std::printf("%.9f,%.12g,%.12g,%.12g,%.12g,%.12g,%.12g,%.12g\n", t_now, x[0], x[1], x[2], x[3], x[4], x[5], x[6]);
  }
  return 0;
}
