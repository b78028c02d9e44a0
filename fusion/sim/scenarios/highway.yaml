# Long straight at constant speed: mono-VO scale and accelerometer bias are only weakly observable here.
name: highway
description: "Highway: 110 km/h, long straights, gentle curves, small grade"
duration_s: 600
motion:
  initial_heading_deg: 75
  grade_amplitude_deg: 0.8
  grade_wavelength_m: 2000
  max_lateral_accel_mps2: 1.0
  plan:
    - {kind: cruise, duration_s: 5}
    - {kind: accelerate, to_mps: 30.5}
    - {kind: cruise, duration_s: 240}
    - {kind: turn, angle_deg: 12}
    - {kind: cruise, duration_s: 120}
    - {kind: turn, angle_deg: -20}
    - {kind: cruise, duration_s: 200}
