# The vehicle never moves: zero-velocity, gravity alignment, bias estimation, heading unobservable.
name: standstill
description: "Standstill: parked vehicle, engine idling"
duration_s: 120
motion:
  initial_heading_deg: 135
  plan:
    - {kind: cruise, duration_s: 120}
