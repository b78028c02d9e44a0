# Multipath between high buildings: degraded status flags (HDOP, satellites), a slowly varying bias and
# outliers inside two intervals.
name: urban-canyon
description: "Urban canyon: city driving with two multipath intervals (biased fixes, outliers, degraded status)"
duration_s: 300
motion:
  initial_heading_deg: 10
  plan:
    - {kind: cruise, duration_s: 5}
    - {kind: accelerate, to_mps: 11}
    - {kind: cruise, duration_s: 15}
    - {kind: turn, angle_deg: 90}
    - {kind: cruise, duration_s: 12}
    - {kind: stop, hold_s: 8}
    - {kind: accelerate, to_mps: 9}
    - {kind: turn, angle_deg: -90}
    - {kind: cruise, duration_s: 20}
    - {kind: turn, angle_deg: 90}
    - {kind: cruise, duration_s: 10}
gnss:
  multipath:
    - {t0_s: 40, t1_s: 100, bias_sigma_m: 4.0, outlier_probability: 0.05}
    - {t0_s: 170, t1_s: 230, bias_sigma_m: 3.0, outlier_probability: 0.08, hdop: 5.0, num_sats: 4}
