# The demo's simulated drive (scripts/demo.py), merged into the built-in urban-loop scenario with
# `fusion simulate urban-loop OUT --config data/scenarios/demo-drive.yaml`: the front camera at 10 fps and
# a 15 s GNSS outage (a tunnel), so the whole chain runs (images -> VO -> fusion) and the estimators differ.
# The CAN speed keeps its 1 % scale error: the graph estimates it, the EKF (no scale state) cannot.
camera: {enabled: true, rate_hz: 10}
gnss:
  outages:
    - {t0_s: 35, t1_s: 50}
