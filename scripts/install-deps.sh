#!/usr/bin/env bash
# Installs every Debian 12 package covar builds, tests or benchmarks with.
# Idempotent: when all packages are present it changes nothing and runs no apt-get.
set -euo pipefail

packages=(
  # toolchain
  build-essential cmake ninja-build pkg-config git
  # numerics and formats
  libeigen3-dev libsuitesparse-dev libnlopt-cxx-dev libnlopt-dev libhdf5-dev zlib1g-dev libxxhash-dev
  # run traffic encryption and authentication (comm/crypto.h): libsodium, and OpenSSL's
  # libcrypto for AES-256-GCM with VAES
  libsodium-dev libssl-dev
  # images and video (imgproc, imgcodecs, videoio with the FFmpeg backend)
  libopencv-dev
  # transport: Cyclone DDS C API and idlc
  cyclonedds-dev cyclonedds-tools
  # config, CLI, logging, JSON
  libtomlplusplus-dev libcli11-dev libspdlog-dev libfmt-dev nlohmann-json3-dev
  # tests and benchmarks; clang and its runtimes for the libFuzzer targets (scripts/fuzz.sh)
  libgtest-dev libgmock-dev libbenchmark-dev clang libclang-rt-14-dev
  # the Python module (python/, docs/python.md) and its test, run by /usr/bin/python3
  pybind11-dev python3-dev python3-numpy
  # run report test (headless browser) and the PyTorch baseline of the benchmark; Debian's torch
  # calls whatever libblas.so.3 is, and the reference BLAS runs ~3 GFLOP/s: OpenBLAS takes over
  # that alternative (covar's own products are Eigen's and do not use it)
  chromium python3-torch libopenblas0-openmp
)

missing=()
for p in "${packages[@]}"; do
  if ! dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q '^install ok installed$'; then
    missing+=("$p")
  fi
done

if [ ${#missing[@]} -eq 0 ]; then
  echo "install-deps: all ${#packages[@]} packages present"
  exit 0
fi

echo "install-deps: installing ${#missing[@]} packages: ${missing[*]}"
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
echo "install-deps: done"
