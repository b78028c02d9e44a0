// nanobind binding of the real-time EKF (fusion/rt/ekf.hpp) and its batch driver (fusion/rt/runner.hpp).
// Python side: fusion/estimation/ekf_cpp.py. Records are built as fusion.estimation.ekf.UpdateRecord objects.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>

#include <cstring>
#include <memory>
#include <stdexcept>
#include <string>
#include <vector>

#include "ekf.hpp"
#include "runner.hpp"

#ifndef FUSION_RT_SOURCE_HASH
#define FUSION_RT_SOURCE_HASH "unknown"
#endif

namespace nb = nanobind;
using namespace nb::literals;
using namespace fusion_rt;

namespace {

// UpdateRecord class and the names of the sensor and reason codes, handed over by ekf_cpp.py at import
// (allocated once and never freed: no Python object is released after the interpreter has finalised)
struct Globals {
  nb::object record_cls;
  std::vector<nb::object> sensor_names;  // by Sensor code
  std::vector<nb::object> reason_names;  // 0 "", 1 "nis", 2 "no_clone"
  nb::object no_external;                // empty list: the stepwise filter has no external reason codes
};
Globals& G() {
  static Globals* g = new Globals();
  return *g;
}

nb::object reason_name(std::int32_t code, nb::handle external) {
  if (code >= REASON_EXTERNAL) {
    nb::list ext = nb::borrow<nb::list>(external);
    const std::size_t k = static_cast<std::size_t>(code - REASON_EXTERNAL);
    if (k < ext.size()) return ext[k];
    throw std::out_of_range("reason code " + std::to_string(code) + " has no name");
  }
  if (code < 0 || static_cast<std::size_t>(code) >= G().reason_names.size())
    throw std::out_of_range("reason code " + std::to_string(code));
  return G().reason_names[code];
}

template <typename T>
nb::object to_record(const UpdateRecord<T>& r, nb::handle external = nb::handle()) {
  if (!G().record_cls.is_valid()) throw std::runtime_error("fusion.rt._ekf_rt: set_record_type was not called");
  nb::object innov = nb::steal(PyTuple_New(r.m));
  for (int i = 0; i < r.m; ++i) PyTuple_SET_ITEM(innov.ptr(), i, PyFloat_FromDouble(static_cast<double>(r.innovation[i])));
  return G().record_cls(r.t, G().sensor_names.at(static_cast<std::size_t>(r.sensor)), innov, static_cast<double>(r.nis), r.dof,
                      r.accepted, reason_name(r.reason, external.is_valid() ? external : G().no_external),
                      static_cast<double>(r.log_det_s));
}

template <typename T, std::size_t N>
using Fixed = nb::ndarray<const T, nb::shape<N>, nb::c_contig, nb::device::cpu>;
template <typename T>
using Vec = nb::ndarray<const T, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

template <typename T>
nb::ndarray<nb::numpy, T> to_numpy(const T* data, std::initializer_list<std::size_t> shape) {
  std::size_t n = 1;
  for (std::size_t s : shape) n *= s;
  T* buf = new T[n > 0 ? n : 1];
  if (n > 0) std::memcpy(buf, data, n * sizeof(T));
  nb::capsule owner(buf, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  return nb::ndarray<nb::numpy, T>(buf, shape, owner);
}

Sensor sensor_from_name(const std::string& s) {
  for (std::size_t i = 0; i < G().sensor_names.size(); ++i)
    if (nb::cast<std::string>(G().sensor_names[i]) == s) return static_cast<Sensor>(i);
  throw nb::value_error(("unknown sensor name '" + s + "'").c_str());
}

// ------------------------------------------------------------------------------------ stepwise filter
template <typename T>
void bind_filter(nb::module_& m, const char* name) {
  using E = EkfSensorFusion<T>;
  nb::class_<E>(m, name, "The document's EKFSensorFusion (C++): the methods of fusion.estimation.ekf.EkfSensorFusion")
      .def(nb::init<T, T>(), "gyro_noise_density"_a, "accel_noise_density"_a)
      .def("initialization",
           [](E& e, Fixed<T, 7> x0, Fixed<T, 7> p0) { e.initialization(x0.data(), p0.data()); }, "x0"_a, "p0_diag"_a)
      .def("predict", [](E& e, Fixed<T, 3> g, Fixed<T, 3> a, T dt) { e.predict(g.data(), a.data(), dt); }, "gyro"_a,
           "accel"_a, "dt"_a)
      .def("update_gnss",
           [](E& e, Fixed<T, 2> z, T sigma, Fixed<T, 3> lever, T gate, double t) {
             return to_record(e.update_gnss(z.data(), sigma, lever.data(), gate, t));
           },
           "z_en"_a, "sigma_h"_a, "lever"_a, "gate"_a, "t"_a = 0.0)
      .def("update_position",
           [](E& e, Fixed<T, 2> z, Fixed<T, 2> s, T gate, double t, const std::string& sensor) {
             return to_record(e.update_position(z.data(), s.data(), gate, t, sensor_from_name(sensor)));
           },
           "z_en"_a, "sigma_en"_a, "gate"_a, "t"_a = 0.0, "sensor"_a = "vo_position")
      .def("update_speed", [](E& e, T v, T sigma, T gate, double t) { return to_record(e.update_speed(v, sigma, gate, t)); },
           "speed"_a, "sigma"_a, "gate"_a, "t"_a = 0.0)
      .def("update_lateral", [](E& e, T sigma, T gate, double t) { return to_record(e.update_lateral(sigma, gate, t)); },
           "sigma"_a, "gate"_a, "t"_a = 0.0)
      .def("clone", &E::clone)
      .def("update_displacement",
           [](E& e, Fixed<T, 2> d, Fixed<T, 2> s, T gate, double t) {
             return to_record(e.update_displacement(d.data(), s.data(), gate, t));
           },
           "d_en"_a, "sigma_en"_a, "gate"_a, "t"_a = 0.0)
      .def("update_vo",
           [](E& e, nb::ndarray<const T, nb::shape<3, 3>, nb::c_contig, nb::device::cpu> dR, nb::object dir, T sigma_rot,
              T sigma_dir, T min_baseline, T gate, double t) {
             if (dir.is_none()) return to_record(e.update_vo(dR.data(), nullptr, sigma_rot, sigma_dir, min_baseline, gate, t));
             Fixed<T, 3> d = nb::cast<Fixed<T, 3>>(dir);
             return to_record(e.update_vo(dR.data(), d.data(), sigma_rot, sigma_dir, min_baseline, gate, t));
           },
           "body_dR"_a, "body_dir"_a.none(), "sigma_rot"_a, "sigma_dir"_a, "min_baseline_m"_a, "gate"_a, "t"_a = 0.0)
      .def("inflate",
           [](E& e, nb::slice rows, Vec<T> variance) {
             auto [start, stop, step, len] = rows.compute(static_cast<std::size_t>(e.n()));
             if (step != 1) throw nb::value_error("inflate: rows must be a contiguous slice");
             if (variance.shape(0) != len) throw nb::value_error("inflate: one variance per row");
             e.inflate(static_cast<int>(start), static_cast<int>(stop), variance.data());
           },
           "rows"_a, "variance"_a)
      .def("state", [](const E& e) { return to_numpy(e.x(), {N_STATE}); })
      .def("covariance", [](const E& e) {
        T c[N_STATE * N_STATE];
        e.covariance(c);
        return to_numpy(c, {N_STATE, N_STATE});
      })
      .def_prop_ro("n", &E::n)
      .def_prop_ro("has_clone", &E::has_clone)
      .def_prop_ro("gyro_nd", &E::gyro_noise_density)
      .def_prop_ro("accel_nd", &E::accel_noise_density)
      .def_prop_ro("x", [](const E& e) { return to_numpy(e.x(), {static_cast<std::size_t>(e.n())}); }, nb::rv_policy::move)
      .def_prop_ro("P", [](const E& e) {
        const int n = e.n();
        std::vector<T> c(static_cast<std::size_t>(n * n));
        for (int i = 0; i < n; ++i)
          for (int j = 0; j < n; ++j) c[i * n + j] = e.P()[i * N_MAX + j];
        return to_numpy(c.data(), {static_cast<std::size_t>(n), static_cast<std::size_t>(n)});
      }, nb::rv_policy::move);
}

// ---------------------------------------------------------------------------------------- batch runner
template <typename T>
struct PyRunner {
  std::vector<nb::object> keep;  // the input arrays stay alive as long as the runner
  nb::object reasons;            // names of the external reason codes
  RunnerInputs<T> in{};
  std::unique_ptr<Runner<T>> runner;

  template <typename U>
  const U* arr(nb::dict d, const char* key, std::size_t rows, std::size_t cols) {
    if (!d.contains(key)) throw nb::value_error((std::string("runner: missing array '") + key + "'").c_str());
    nb::object o = d[key];
    nb::ndarray<const U, nb::c_contig, nb::device::cpu> a;
    if (!nb::try_cast(o, a))
      throw nb::type_error((std::string("runner: '") + key + "' is not a C-contiguous array of the filter's type").c_str());
    const std::size_t want = rows * cols;
    std::size_t have = 1;
    for (std::size_t i = 0; i < a.ndim(); ++i) have *= a.shape(i);
    if (have != want)
      throw nb::value_error((std::string("runner: array '") + key + "' has " + std::to_string(have) + " elements, expected " +
                             std::to_string(want)).c_str());
    keep.push_back(o);
    return a.data();
  }

  PyRunner(nb::dict a, nb::dict p, nb::list reason_names) : reasons(reason_names) {
    auto len = [&](const char* key) -> std::size_t {
      if (!a.contains(key)) throw nb::value_error((std::string("runner: missing array '") + key + "'").c_str());
      nb::ndarray<nb::ro> arr;
      if (!nb::try_cast(nb::object(a[key]), arr))
        throw nb::type_error((std::string("runner: '") + key + "' is not an array").c_str());
      return arr.ndim() > 0 ? arr.shape(0) : 1;
    };
    const std::size_t n_imu = len("imu_t"), n_ev = len("ev_t"), n_g = len("gnss_sigma"), n_w = len("wheel_speed");
    const std::size_t n_vp = len("vopos_en"), n_vo = len("vo_t0"), n_d = len("disp_t0");
    in.imu_t = arr<double>(a, "imu_t", n_imu, 1);
    in.gyro = arr<T>(a, "gyro", n_imu, 3);
    in.accel = arr<T>(a, "accel", n_imu, 3);
    in.n_imu = static_cast<std::int64_t>(n_imu);
    in.ev_t = arr<double>(a, "ev_t", n_ev, 1);
    in.ev_kind = arr<std::int32_t>(a, "ev_kind", n_ev, 1);
    in.ev_index = arr<std::int32_t>(a, "ev_index", n_ev, 1);
    in.n_ev = static_cast<std::int64_t>(n_ev);
    in.gnss_en = arr<T>(a, "gnss_en", n_g, 2);
    in.gnss_sigma = arr<T>(a, "gnss_sigma", n_g, 1);
    in.gnss_reason = arr<std::int32_t>(a, "gnss_reason", n_g, 1);
    in.gnss_speed = arr<T>(a, "gnss_speed", n_g, 1);
    in.wheel_speed = arr<T>(a, "wheel_speed", n_w, 1);
    in.wheel_sigma = arr<T>(a, "wheel_sigma", n_w, 1);
    in.vopos_en = arr<T>(a, "vopos_en", n_vp, 2);
    in.vopos_sigma = arr<T>(a, "vopos_sigma", n_vp, 2);
    in.vo_dR = arr<T>(a, "vo_dR", n_vo, 9);
    in.vo_dir = arr<T>(a, "vo_dir", n_vo, 3);
    in.vo_has_dir = arr<std::uint8_t>(a, "vo_has_dir", n_vo, 1);
    in.vo_reason = arr<std::int32_t>(a, "vo_reason", n_vo, 1);
    in.vo_t0 = arr<double>(a, "vo_t0", n_vo, 1);
    in.vo_gate = arr<T>(a, "vo_gate", n_vo, 1);
    in.disp_en = arr<T>(a, "disp_en", n_d, 2);
    in.disp_sigma = arr<T>(a, "disp_sigma", n_d, 2);
    in.disp_t0 = arr<double>(a, "disp_t0", n_d, 1);
    // every event must index its stream: checked once here, so the loop needs no checks
    const std::size_t sizes[8] = {n_g, n_w, 1, n_vp, n_vo, n_vo, n_d, n_d};
    for (std::size_t e = 0; e < n_ev; ++e) {
      const std::int32_t k = in.ev_kind[e], i = in.ev_index[e];
      if (k < 0 || k > 7) throw nb::value_error(("runner: event " + std::to_string(e) + " has kind " + std::to_string(k)).c_str());
      if (k != EV_CLONE && k != EV_DCLONE && k != EV_NHC && (i < 0 || static_cast<std::size_t>(i) >= sizes[k]))
        throw nb::value_error(("runner: event " + std::to_string(e) + " indexes element " + std::to_string(i) +
                               " of a stream with " + std::to_string(sizes[k])).c_str());
      if (e > 0 && in.ev_t[e] < in.ev_t[e - 1]) throw nb::value_error("runner: events are not sorted by time");
    }
    RunnerParams<T> rp{};
    auto num = [&](const char* key) -> double {
      if (!p.contains(key)) throw nb::value_error((std::string("runner: missing parameter '") + key + "'").c_str());
      double v;
      if (!nb::try_cast(nb::object(p[key]), v))
        throw nb::type_error((std::string("runner: parameter '") + key + "' is not a number").c_str());
      return v;
    };
    auto vec = [&](const char* key, T* out, std::size_t n) {
      const T* v = arr<T>(p, key, n, 1);
      for (std::size_t i = 0; i < n; ++i) out[i] = v[i];
    };
    rp.gyro_nd = static_cast<T>(num("gyro_nd"));
    rp.accel_nd = static_cast<T>(num("accel_nd"));
    vec("x0", rp.x0.data(), 7);
    vec("p0_diag", rp.p0_diag.data(), 7);
    vec("lever", rp.lever.data(), 3);
    rp.t_init = num("t_init");
    rp.k0 = static_cast<std::int64_t>(num("k0"));
    rp.max_dt = num("max_dt");
    rp.out_dt = num("out_dt");
    rp.max_consecutive_rejections = static_cast<std::int32_t>(num("max_consecutive_rejections"));
    rp.reopen_consistent_fixes = static_cast<std::int32_t>(num("reopen_consistent_fixes"));
    rp.reopen_sigma = static_cast<T>(num("reopen_sigma"));
    rp.reopen_velocity_error = static_cast<T>(num("reopen_velocity_error"));
    rp.reopen_accel_error = static_cast<T>(num("reopen_accel_error"));
    rp.gate_gnss = static_cast<T>(num("gate_gnss"));
    rp.gate_wheel = static_cast<T>(num("gate_wheel"));
    rp.gate_nhc = static_cast<T>(num("gate_nhc"));
    rp.gate_vopos = static_cast<T>(num("gate_vopos"));
    rp.sigma_lateral = static_cast<T>(num("sigma_lateral"));
    rp.sigma_rot = static_cast<T>(num("sigma_rot"));
    rp.sigma_dir = static_cast<T>(num("sigma_dir"));
    rp.min_baseline = static_cast<T>(num("min_baseline"));
    rp.learn.scale_on = num("learn_scale_on") != 0.0;
    rp.learn.bias_on = num("learn_bias_on") != 0.0;
    rp.learn.sigma_w = num("learn_sigma_w");
    rp.learn.sigma_g = num("learn_sigma_g");
    rp.learn.q = num("learn_q");
    rp.learn.scale_sigma = num("learn_scale_sigma");
    rp.learn.max_accel = num("learn_max_accel");
    rp.learn.gate = num("learn_gate");
    rp.learn.tau = num("learn_tau");
    rp.learn.tau_max = num("learn_tau_max");
    rp.learn.aided_s = num("learn_aided_s");
    rp.learn.bias_max = num("learn_bias_max");
    runner = std::make_unique<Runner<T>>(in, rp);
  }
};

template <typename T>
void bind_runner(nb::module_& m, const char* name) {
  using R = PyRunner<T>;
  nb::class_<R>(m, name, "ekf_runner's loop over the IMU and the sorted event list, in C++ (fusion/rt/runner.hpp)")
      .def(nb::init<nb::dict, nb::dict, nb::list>(), "arrays"_a, "params"_a, "reason_names"_a)
      .def("run", [](R& r, std::int64_t k_stop) {
        nb::gil_scoped_release release;  // pure C++ on arrays the runner keeps alive
        return r.runner->run(k_stop);
      }, "k_stop"_a, "process the IMU intervals up to index k_stop; True when the data is exhausted")
      .def_prop_ro("k", [](const R& r) { return r.runner->k(); })
      .def_prop_ro("k_begin", [](const R& r) { return r.runner->k_begin(); })
      .def("outputs", [](const R& r) {
        const auto& rr = *r.runner;
        const std::size_t n = rr.out_t().size();
        return nb::make_tuple(to_numpy(rr.out_t().data(), {n}), to_numpy(rr.out_x().data(), {n, N_STATE}),
                              to_numpy(rr.out_P().data(), {n, N_STATE, N_STATE}));
      }, "(t, x (N x 7), P (N x 7 x 7)) recorded so far")
      .def("records", [](const R& r) {
        nb::list out;
        for (const auto& rec : r.runner->records()) out.append(to_record(rec, r.reasons));
        return out;
      }, "every update record, as fusion.estimation.ekf.UpdateRecord")
      .def("lockouts", [](const R& r) {
        nb::list out;
        for (const auto& lo : r.runner->lockouts()) out.append(nb::make_tuple(lo.first, lo.second));
        return out;
      }, "(t, fixes refused in a row) of each gate lock-out recovery")
      .def("learning", [](const R& r) {
        const EkfLearning& l = r.runner->learning();
        return nb::make_tuple(l.scale(), l.scale_var(), l.scale_updates(), l.bias());
      }, "(wheel-speed scale, its variance, GNSS speed pairs used, gyro z bias [rad/s]) learnt so far (learn.hpp)")
      .def("state", [](const R& r) { return to_numpy(r.runner->ekf().x(), {N_STATE}); });
}

}  // namespace

NB_MODULE(_ekf_rt, m) {
  m.doc() = "The document's real-time EKF in C++ (fusion/rt): stepwise filter and batch runner, double and float";
  m.attr("SOURCE_HASH") = FUSION_RT_SOURCE_HASH;
  m.attr("REASON_EXTERNAL") = static_cast<int>(REASON_EXTERNAL);
  m.def("set_record_type", [](nb::object cls, nb::list sensors, nb::list reasons) {
    G().record_cls = cls;
    G().sensor_names.clear();
    for (nb::handle s : sensors) G().sensor_names.push_back(nb::borrow(s));
    G().reason_names.clear();
    for (nb::handle s : reasons) G().reason_names.push_back(nb::borrow(s));
    G().no_external = nb::list();
  }, "record_cls"_a, "sensor_names"_a, "reason_names"_a);
  m.def("wrap_angle", [](double a) { return wrap_angle(a); }, "angle_rad"_a);
  m.def("wrap_angle_f", [](float a) { return wrap_angle(a); }, "angle_rad"_a);
  bind_filter<double>(m, "EkfSensorFusion");
  bind_filter<float>(m, "EkfSensorFusionF");
  bind_runner<double>(m, "Runner");
  bind_runner<float>(m, "RunnerF");
}
