cmake_minimum_required(VERSION 3.25)
project(covar VERSION 0.1.0 LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
include(GNUInstallDirs)

if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

option(COVAR_NATIVE "Compile for this CPU (-march=native)" ON)
option(COVAR_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(COVAR_WERROR "Treat warnings as errors" OFF)
# The parts that need test-only packages (install-deps.sh --test) are AUTO by default: built when
# their packages are found, skipped with a message otherwise, so a machine set up for training
# only (install-deps.sh with no flag, what scripts/demo.sh uses) configures and builds. ON
# requires the packages (scripts/test.sh passes ON so that a missing one fails loudly).
set(COVAR_BUILD_TESTS AUTO CACHE STRING "Build the GoogleTest suite: ON, OFF or AUTO (when GoogleTest is found)")
set(COVAR_BUILD_BENCH AUTO CACHE STRING "Build the Google Benchmark micro-benchmarks: ON, OFF or AUTO")
set(COVAR_PYTHON AUTO CACHE STRING "Build the covar Python module (pybind11): ON, OFF or AUTO")
foreach(v COVAR_BUILD_TESTS COVAR_BUILD_BENCH COVAR_PYTHON)
  set_property(CACHE ${v} PROPERTY STRINGS AUTO ON OFF)
endforeach()
# libFuzzer targets for the readers of untrusted files (fuzz/, docs/fuzzing.md): clang only, in
# a build directory of their own (scripts/fuzz.sh). Builds just the libraries the targets need.
option(COVAR_FUZZ "Build the libFuzzer targets (clang; ASan+UBSan)" OFF)

add_library(covar_flags INTERFACE)
# covar_flags is exported with the libraries (covar::flags): what a consumer must compile with to
# share Eigen types with them (-march=native changes Eigen's alignment and vector paths) and the
# sanitizers stay in its interface; warnings and -O3 are covar's own and stay in the build tree.
target_compile_options(covar_flags INTERFACE "$<BUILD_INTERFACE:-Wall;-Wextra;-Wpedantic;-Wno-unused-parameter>")
# GCC 12 reports false "maybe uninitialized" warnings inside its own AVX-512 intrinsic headers.
if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
  target_compile_options(covar_flags INTERFACE $<BUILD_INTERFACE:-Wno-maybe-uninitialized>)
  # Config structs have in-class defaults; initialising only their first fields ({lr, betas})
  # is deliberate and well defined, so -Wextra's missing-field-initializers is only noise here.
  target_compile_options(covar_flags INTERFACE $<BUILD_INTERFACE:-Wno-missing-field-initializers>)
endif()
if(COVAR_WERROR)
  target_compile_options(covar_flags INTERFACE $<BUILD_INTERFACE:-Werror>)
endif()
if(COVAR_NATIVE)
  target_compile_options(covar_flags INTERFACE -march=native)
endif()
if(CMAKE_BUILD_TYPE STREQUAL "Release")
  target_compile_options(covar_flags INTERFACE $<BUILD_INTERFACE:-O3>)
endif()
if(COVAR_SANITIZE)
  target_compile_options(covar_flags INTERFACE -fsanitize=address,undefined -fno-omit-frame-pointer)
  target_link_options(covar_flags INTERFACE -fsanitize=address,undefined)
endif()
if(COVAR_FUZZ)
  if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
    message(FATAL_ERROR "COVAR_FUZZ=ON needs clang (CC=clang CXX=clang++; scripts/fuzz.sh does this)")
  endif()
  # Libraries get the coverage instrumentation; only the targets link libFuzzer's main. UB aborts
  # (no recovery), so libFuzzer sees it as a crash and keeps the input.
  target_compile_options(covar_flags INTERFACE -fsanitize=fuzzer-no-link,address,undefined
                         -fno-sanitize-recover=all -fno-omit-frame-pointer -g)
  target_link_options(covar_flags INTERFACE -fsanitize=address,undefined)
  set(COVAR_BUILD_TESTS OFF CACHE BOOL "" FORCE)
  set(COVAR_BUILD_BENCH OFF CACHE BOOL "" FORCE)
  set(COVAR_PYTHON OFF CACHE BOOL "" FORCE)
endif()
# Eigen must not start its own OpenMP pool: covar splits work itself, by fixed tiles, so that
# results do not depend on the thread count (DESIGN §4).
target_compile_definitions(covar_flags INTERFACE EIGEN_DONT_PARALLELIZE)

find_package(Threads REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(fmt REQUIRED)
find_package(spdlog REQUIRED)
find_package(nlohmann_json REQUIRED)
find_package(CLI11 REQUIRED)
find_package(PkgConfig REQUIRED)
pkg_check_modules(TOMLPP REQUIRED IMPORTED_TARGET tomlplusplus)
pkg_check_modules(XXHASH REQUIRED IMPORTED_TARGET libxxhash)
pkg_check_modules(LIBZIP REQUIRED IMPORTED_TARGET libzip)
pkg_check_modules(SODIUM REQUIRED IMPORTED_TARGET libsodium)
pkg_check_modules(EXPAT REQUIRED IMPORTED_TARGET expat)

# covar_part(VAR FOUND WHAT HINT): VAR_ENABLED from an ON/OFF/AUTO option whose part needs the
# packages that set FOUND. AUTO says what it skips and how to get it; ON without them is an error.
macro(covar_part var found what hint)
  string(TOUPPER "${${var}}" covar_part_value)
  if(covar_part_value STREQUAL "AUTO")
    if(${found})
      set(${var}_ENABLED ON)
    else()
      set(${var}_ENABLED OFF)
      message(STATUS "covar: ${what} not found: ${var} is off (${hint})")
    endif()
  elseif(${var})
    if(NOT ${found})
      message(FATAL_ERROR "${var}=ON needs ${what} (${hint})")
    endif()
    set(${var}_ENABLED ON)
  else()
    set(${var}_ENABLED OFF)
  endif()
endmacro()

# The Python module (python/, docs/python.md), built for Debian's /usr/bin/python3 unless
# Python_EXECUTABLE names another, when pybind11 and that Python's headers are found. Its
# libraries are then compiled position-independent (they are linked into a shared object);
# -fno-semantic-interposition keeps the code what -fPIE, the default, makes of it.
if(COVAR_PYTHON STREQUAL "AUTO" OR COVAR_PYTHON)
  if(NOT DEFINED Python_EXECUTABLE AND EXISTS /usr/bin/python3)
    set(Python_EXECUTABLE /usr/bin/python3 CACHE FILEPATH "The Python the covar module is built for")
  endif()
  find_package(Python COMPONENTS Interpreter Development.Module QUIET)
  if(Python_FOUND)
    set(PYBIND11_FINDPYTHON ON)
    find_package(pybind11 CONFIG QUIET)
  endif()
endif()
covar_part(COVAR_PYTHON pybind11_FOUND "pybind11 and Python 3 headers"
           "bash scripts/install-deps.sh --python")
if(COVAR_PYTHON_ENABLED)
  set(CMAKE_POSITION_INDEPENDENT_CODE ON)
  if(CMAKE_CXX_COMPILER_ID STREQUAL "GNU")
    target_compile_options(covar_flags INTERFACE $<BUILD_INTERFACE:-fno-semantic-interposition>)
  endif()
endif()

# Folders in dependency order (DESIGN §1): each one that exists adds its own library. The fuzz
# targets need only core, data and comm (they compile checkpoints/safetensors.cpp themselves).
set(covar_dirs core model data optim checkpoints comm worker report trainer sweep apps)
if(COVAR_FUZZ)
  set(covar_dirs core data comm)
endif()
foreach(dir ${covar_dirs})
  if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/${dir}/CMakeLists.txt)
    add_subdirectory(${dir})
  endif()
endforeach()

if(COVAR_PYTHON_ENABLED)
  add_subdirectory(python)
endif()

if(COVAR_FUZZ)
  enable_testing()
  add_subdirectory(fuzz)
endif()

if(COVAR_BUILD_TESTS STREQUAL "AUTO" OR COVAR_BUILD_TESTS)
  find_package(GTest QUIET)
endif()
covar_part(COVAR_BUILD_TESTS GTest_FOUND "GoogleTest" "bash scripts/install-deps.sh --test")
if(COVAR_BUILD_TESTS_ENABLED)
  enable_testing()
  include(GoogleTest)
  add_subdirectory(tests)
endif()
if(COVAR_BUILD_BENCH STREQUAL "AUTO" OR COVAR_BUILD_BENCH)
  find_package(benchmark QUIET)
endif()
covar_part(COVAR_BUILD_BENCH benchmark_FOUND "Google Benchmark" "bash scripts/install-deps.sh --test")
if(COVAR_BUILD_BENCH_ENABLED)
  add_subdirectory(bench)
endif()

if(NOT COVAR_FUZZ)
  include(cmake/install.cmake)
endif()
