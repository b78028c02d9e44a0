# City driving: 50 km/h legs, right turns, stops at traffic lights with standstill, a 5 s standstill at the
# start (gravity alignment). The plan repeats until the duration is reached.
name: urban-loop
description: "City loop: 50 km/h legs, 90 deg turns, traffic-light stops (standstill), road grade"
duration_s: 600
motion:
  initial_heading_deg: 30
  plan:
    - {kind: cruise, duration_s: 5}
    - {kind: accelerate, to_mps: 13.9}
    - {kind: cruise, duration_s: 12}
    - {kind: turn, angle_deg: 90}
    - {kind: cruise, duration_s: 10}
    - {kind: stop, hold_s: 12}
    - {kind: accelerate, to_mps: 11}
    - {kind: cruise, duration_s: 8}
    - {kind: turn, angle_deg: 90}
    - {kind: accelerate, to_mps: 13.9}
    - {kind: cruise, duration_s: 14}
    - {kind: turn, angle_deg: -90}
    - {kind: cruise, duration_s: 6}
    - {kind: turn, angle_deg: 90}
    - {kind: cruise, duration_s: 10}
    - {kind: stop, hold_s: 6}
    - {kind: accelerate, to_mps: 12}
    - {kind: cruise, duration_s: 8}
    - {kind: turn, angle_deg: 90}
    - {kind: cruise, duration_s: 6}
    - {kind: stop, hold_s: 0}
