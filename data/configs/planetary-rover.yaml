# Every value here has a source other than the ground truth: the rover's own GNSS speed (it drives at ~0.37 m/s,
# `fusion info`), and the clock-offset search the converter runs on the data.
# The planetary rover drives slowly: start the heading from the course above 0.2 m/s.
sensors:
  init:
    min_speed_mps: 0.2
# At that speed its GNSS course is noisy: average 4 s before differentiating, for the clock-offset estimate
# of `fusion info --estimate-clock-offset` (the converter applies the same estimate; the NaveGo streams'
# clocks are seconds apart).
sync:
  max_offset_s: 20.0
  min_speed_mps: 0.2
  course_smooth_s: 4.0
