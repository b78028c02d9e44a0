# The real-time EKF's Python extension (fusion.rt._ekf_rt), built by scikit-build-core during `pip install`.
# Without a C++ compiler nothing is built and the package installs as pure Python: the EKF then runs on the
# numpy backend (fusion/estimation/ekf_cpp.py says why when --backend cpp is asked for).
cmake_minimum_required(VERSION 3.18...3.31)
project(fusion_rt LANGUAGES NONE)

include(CheckLanguage)
check_language(CXX)
if(NOT CMAKE_CXX_COMPILER)
  message(WARNING "fusion: no C++ compiler found; the C++ EKF (fusion.rt._ekf_rt) is not built, the Python EKF is used")
  return()
endif()
enable_language(CXX)
set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)

find_package(Python 3.11 REQUIRED COMPONENTS Interpreter Development.Module)
find_package(nanobind CONFIG REQUIRED)

# the hash of the sources compiled in: fusion/estimation/ekf_cpp.py refuses a stale build (sources edited since)
set(FUSION_RT_SOURCES ekf.hpp runner.hpp _ekf_rt.cpp)
set(_hash_input "")
foreach(f IN LISTS FUSION_RT_SOURCES)
  file(SHA256 "${CMAKE_CURRENT_SOURCE_DIR}/${f}" _h)
  string(APPEND _hash_input "${_h}")
endforeach()
string(SHA256 FUSION_RT_SOURCE_HASH "${_hash_input}")
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS ${FUSION_RT_SOURCES})

nanobind_add_module(_ekf_rt NB_STATIC _ekf_rt.cpp)
target_compile_definitions(_ekf_rt PRIVATE FUSION_RT_SOURCE_HASH="${FUSION_RT_SOURCE_HASH}")
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  # no -ffast-math: the C++ filter must give the Python filter's numbers (tests/test_ekf_cpp.py, 1e-9)
  target_compile_options(_ekf_rt PRIVATE -O2 -Wall -Wextra -ffp-contract=off)
endif()
install(TARGETS _ekf_rt LIBRARY DESTINATION fusion/rt)
