# The planetary rover drives slowly (~0.3 m/s): start the heading from the course above 0.2 m/s.
sensors:
  init:
    min_speed_mps: 0.2
