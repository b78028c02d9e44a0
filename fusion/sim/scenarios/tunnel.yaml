# A GNSS outage (tunnel) of 60 s in a 20 m/s drive; change gnss.outages to set its length.
name: tunnel
description: "Tunnel: 72 km/h with a 60 s GNSS outage from t=60 s"
duration_s: 180
motion:
  initial_heading_deg: -40
  max_lateral_accel_mps2: 2.0
  plan:
    - {kind: cruise, duration_s: 5}
    - {kind: accelerate, to_mps: 20}
    - {kind: cruise, duration_s: 40}
    - {kind: turn, angle_deg: 30}
    - {kind: cruise, duration_s: 40}
    - {kind: turn, angle_deg: -45}
    - {kind: cruise, duration_s: 60}
gnss:
  outages:
    - {t0_s: 60, t1_s: 120}
