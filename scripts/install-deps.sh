#!/usr/bin/env bash
# Installs the Debian 12 packages covar needs, by what you want to do (docs/building.md):
#   scripts/install-deps.sh            training: build covar and run it (scripts/demo.sh uses this)
#   scripts/install-deps.sh --python   + the Python module (pybind11, python/, docs/python.md)
#   scripts/install-deps.sh --test     + the test suite and the benchmarks: GoogleTest, Google
#                                        Benchmark, headless Chromium, the Python module, PyTorch
#                                        for bench/torch_baseline.py (scripts/test.sh uses this)
#   scripts/install-deps.sh --fuzz     + clang and its libFuzzer runtime (scripts/fuzz.sh)
#   scripts/install-deps.sh --format   + clang-format (scripts/check-format.sh)
#   scripts/install-deps.sh --all      all of the above
# Flags combine. Idempotent: when all asked-for packages are present it runs no apt-get.
set -euo pipefail

training=(
  # toolchain
  build-essential cmake ninja-build pkg-config git
  # numerics and formats
  libeigen3-dev libsuitesparse-dev libnlopt-cxx-dev libnlopt-dev libhdf5-dev zlib1g-dev libxxhash-dev
  # .npz archives (data/numpy_io.cpp; docs/datasets.md, "Reading .npz")
  libzip-dev
  # JIT kernels for the float GEMM tiles (model/gemm.cpp; docs/performance.md, "GEMM kernels")
  libxsmm-dev
  # run traffic encryption and authentication (comm/crypto.h): libsodium (keys, XChaCha20-Poly1305)
  libsodium-dev
  # images and video (imgproc, imgcodecs, videoio with the FFmpeg backend)
  libopencv-dev
  # transport: Cyclone DDS C API and idlc; expat reads a user's DDS XML to check it (comm/netplan.h)
  cyclonedds-dev cyclonedds-tools libexpat1-dev
  # config, CLI, logging, JSON
  libtomlplusplus-dev libcli11-dev libspdlog-dev libfmt-dev nlohmann-json3-dev
)
python=(
  # the Python module (python/, docs/python.md) and its test, run by /usr/bin/python3
  pybind11-dev python3-dev python3-numpy
)
testing=(
  # the GoogleTest suite and the Google Benchmark programs in bench/
  libgtest-dev libgmock-dev libbenchmark-dev
  # the report tests load the pages in headless Chromium
  chromium
  # the PyTorch baseline of the benchmark; Debian's torch calls whatever libblas.so.3 is, and the
  # reference BLAS runs ~3 GFLOP/s: both OpenBLAS builds, which bench/torch_baseline.py tries in
  # turn (and `covar bench` measures as the library SGEMM); covar's own products do not use them
  python3-torch libopenblas0-openmp libopenblas0-pthread
)
formatting=(
  # the formatting check of CI (scripts/check-format.sh, .clang-format)
  clang-format
)
fuzzing=(
  # clang and its runtimes for the libFuzzer targets (scripts/fuzz.sh, docs/fuzzing.md)
  clang libclang-rt-14-dev
)

# AES-256-GCM with VAES (comm/crypto.cpp): Intel's libipsec-mb, packaged for x86-64 only
[[ $(dpkg --print-architecture) == amd64 ]] && training+=(libipsec-mb-dev)

packages=("${training[@]}")
for arg in "$@"; do
  case $arg in
    --python) packages+=("${python[@]}") ;;
    --test) packages+=("${python[@]}" "${testing[@]}") ;;
    --fuzz) packages+=("${fuzzing[@]}") ;;
    --format) packages+=("${formatting[@]}") ;;
    --all) packages+=("${python[@]}" "${testing[@]}" "${fuzzing[@]}" "${formatting[@]}") ;;
    *) echo "install-deps: unknown flag $arg (--python, --test, --fuzz, --format, --all)" >&2; exit 2 ;;
  esac
done
mapfile -t packages < <(printf '%s\n' "${packages[@]}" | sort -u)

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
