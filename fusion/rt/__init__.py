"""The document's real-time EKF in C++17 (``docs/realtime-ekf.md``).

``ekf.hpp`` (the filter, header-only, ``std::array`` storage, ``double`` or ``float``), ``runner.hpp`` (the batch
driver of ``fusion/estimation/ekf_runner.py``), ``ekf_c.h``/``ekf_c.cpp`` (a plain C ABI for embedding),
``example/`` (a program that replays a dataset folder) and ``_ekf_rt`` (the nanobind extension, built by
``pip install``; used through :mod:`fusion.estimation.ekf_cpp`).
"""
