/* Plain C ABI over fusion_rt::EkfSensorFusion<double> (fusion/rt/ekf.hpp) for embedding.
 *
 * No heap: the caller owns the filter's storage (static, stack or its own pool), fusion_ekf_storage_size()
 * bytes aligned to fusion_ekf_storage_align(). No function allocates, throws or does IO. Arrays are plain
 * double pointers: state [P_E, P_N, psi, theta, phi, V_E, V_N]; 3x3 matrices row-major. */
#ifndef FUSION_RT_EKF_C_H
#define FUSION_RT_EKF_C_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct fusion_ekf fusion_ekf; /* opaque */

/* sensor codes (fusion_ekf_record.sensor) */
enum { FUSION_EKF_GNSS = 0, FUSION_EKF_VO_POSITION = 1, FUSION_EKF_WHEEL = 2, FUSION_EKF_NONHOLONOMIC = 3, FUSION_EKF_VO = 4 };
/* reason codes (fusion_ekf_record.reason): 0 accepted, 1 refused by the NIS gate, 2 no VO clone */
enum { FUSION_EKF_ACCEPTED = 0, FUSION_EKF_REASON_NIS = 1, FUSION_EKF_REASON_NO_CLONE = 2 };

typedef struct fusion_ekf_record {
  double t;
  int32_t sensor;
  int32_t m; /* innovation elements used */
  double innovation[4];
  double nis;
  int32_t dof;
  int32_t accepted;
  int32_t reason;
} fusion_ekf_record;

size_t fusion_ekf_storage_size(void);
size_t fusion_ekf_storage_align(void);
/* Construct the filter in storage; returns the handle (== storage) or NULL when storage is NULL/misaligned. */
fusion_ekf* fusion_ekf_create(void* storage, double gyro_noise_density, double accel_noise_density);
void fusion_ekf_initialization(fusion_ekf* f, const double x0[7], const double p0_diag[7]);
void fusion_ekf_predict(fusion_ekf* f, const double gyro[3], const double accel[3], double dt);
fusion_ekf_record fusion_ekf_update_gnss(fusion_ekf* f, const double z_en[2], double sigma_h, const double lever[3],
                                         double gate, double t);
fusion_ekf_record fusion_ekf_update_position(fusion_ekf* f, const double z_en[2], const double sigma_en[2], double gate,
                                             double t);
fusion_ekf_record fusion_ekf_update_speed(fusion_ekf* f, double speed, double sigma, double gate, double t);
fusion_ekf_record fusion_ekf_update_lateral(fusion_ekf* f, double sigma, double gate, double t);
void fusion_ekf_clone(fusion_ekf* f);
fusion_ekf_record fusion_ekf_update_displacement(fusion_ekf* f, const double d_en[2], const double sigma_en[2],
                                                 double gate, double t);
/* body_dir may be NULL (rotation only) */
fusion_ekf_record fusion_ekf_update_vo(fusion_ekf* f, const double body_dR[9], const double* body_dir, double sigma_rot,
                                       double sigma_dir, double min_baseline_m, double gate, double t);
void fusion_ekf_inflate(fusion_ekf* f, int begin, int end, const double* variance);
void fusion_ekf_state(const fusion_ekf* f, double out[7]);
void fusion_ekf_covariance(const fusion_ekf* f, double out[49]);
double fusion_ekf_wrap_angle(double a);

#ifdef __cplusplus
}
#endif
#endif
