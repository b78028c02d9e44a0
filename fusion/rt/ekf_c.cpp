// The C ABI of fusion/rt/ekf_c.h: thin casts over fusion_rt::EkfSensorFusion<double>.
#include "ekf_c.h"

#include <cstdint>
#include <new>

#include "ekf.hpp"

using Ekf = fusion_rt::EkfSensorFusion<double>;

namespace {
Ekf* cast(fusion_ekf* f) { return reinterpret_cast<Ekf*>(f); }
const Ekf* cast(const fusion_ekf* f) { return reinterpret_cast<const Ekf*>(f); }
fusion_ekf_record to_c(const Ekf::Record& r) {
  fusion_ekf_record c{};
  c.t = r.t;
  c.sensor = static_cast<int32_t>(r.sensor);
  c.m = r.m;
  for (int i = 0; i < 4; ++i) c.innovation[i] = i < r.m ? r.innovation[i] : 0.0;
  c.nis = r.nis;
  c.dof = r.dof;
  c.accepted = r.accepted ? 1 : 0;
  c.reason = r.reason;
  return c;
}
}  // namespace

extern "C" {

size_t fusion_ekf_storage_size(void) { return sizeof(Ekf); }
size_t fusion_ekf_storage_align(void) { return alignof(Ekf); }

fusion_ekf* fusion_ekf_create(void* storage, double gyro_nd, double accel_nd) {
  if (storage == nullptr || reinterpret_cast<std::uintptr_t>(storage) % alignof(Ekf) != 0) return nullptr;
  return reinterpret_cast<fusion_ekf*>(new (storage) Ekf(gyro_nd, accel_nd));  // placement: no heap
}
void fusion_ekf_initialization(fusion_ekf* f, const double x0[7], const double p0_diag[7]) { cast(f)->initialization(x0, p0_diag); }
void fusion_ekf_predict(fusion_ekf* f, const double gyro[3], const double accel[3], double dt) { cast(f)->predict(gyro, accel, dt); }
fusion_ekf_record fusion_ekf_update_gnss(fusion_ekf* f, const double z_en[2], double sigma_h, const double lever[3],
                                         double gate, double t) {
  return to_c(cast(f)->update_gnss(z_en, sigma_h, lever, gate, t));
}
fusion_ekf_record fusion_ekf_update_position(fusion_ekf* f, const double z_en[2], const double sigma_en[2], double gate,
                                             double t) {
  return to_c(cast(f)->update_position(z_en, sigma_en, gate, t));
}
fusion_ekf_record fusion_ekf_update_speed(fusion_ekf* f, double speed, double sigma, double gate, double t) {
  return to_c(cast(f)->update_speed(speed, sigma, gate, t));
}
fusion_ekf_record fusion_ekf_update_lateral(fusion_ekf* f, double sigma, double gate, double t) {
  return to_c(cast(f)->update_lateral(sigma, gate, t));
}
void fusion_ekf_clone(fusion_ekf* f) { cast(f)->clone(); }
fusion_ekf_record fusion_ekf_update_displacement(fusion_ekf* f, const double d_en[2], const double sigma_en[2],
                                                 double gate, double t) {
  return to_c(cast(f)->update_displacement(d_en, sigma_en, gate, t));
}
fusion_ekf_record fusion_ekf_update_vo(fusion_ekf* f, const double body_dR[9], const double* body_dir, double sigma_rot,
                                       double sigma_dir, double min_baseline_m, double gate, double t) {
  return to_c(cast(f)->update_vo(body_dR, body_dir, sigma_rot, sigma_dir, min_baseline_m, gate, t));
}
void fusion_ekf_inflate(fusion_ekf* f, int begin, int end, const double* variance) { cast(f)->inflate(begin, end, variance); }
void fusion_ekf_state(const fusion_ekf* f, double out[7]) { cast(f)->state(out); }
void fusion_ekf_covariance(const fusion_ekf* f, double out[49]) { cast(f)->covariance(out); }
double fusion_ekf_wrap_angle(double a) { return fusion_rt::wrap_angle(a); }
}
