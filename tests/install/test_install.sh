#!/bin/bash
# The install rules and the exported package (issue 19 item 6): `cmake --install` of this build
# into a temporary prefix, then tests/install/consumer/ configured with find_package(covar), built and
# run against it; and the installed completion script and configs are where they should be.
#   test_install.sh BUILD_DIR SOURCE_DIR
set -euo pipefail
build=$1 src=$2
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
prefix=$tmp/prefix

cmake --install "$build" --prefix "$prefix" >"$tmp/install.log" || { cat "$tmp/install.log"; exit 1; }
for f in bin/covar share/bash-completion/completions/covar share/covar/configs/tiny.toml \
         include/covar/core/error.h include/covar/comm/protocol.h lib/cmake/covar/covarConfig.cmake; do
  [[ -e $prefix/$f ]] || { echo "FAIL: $f not installed"; exit 1; }
done
"$prefix/bin/covar" completion bash | cmp -s - "$prefix/share/bash-completion/completions/covar" ||
  { echo "FAIL: the installed completion script is not the installed binary's"; exit 1; }

generator=()
command -v ninja >/dev/null && generator=(-G Ninja)
# Only the prefix: the consumer must find covar (and covar its dependencies) from there alone.
cmake -S "$src/tests/install/consumer" -B "$tmp/consumer" "${generator[@]}" -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_PREFIX_PATH="$prefix" >"$tmp/configure.log" 2>&1 || { cat "$tmp/configure.log"; exit 1; }
cmake --build "$tmp/consumer" >"$tmp/build.log" 2>&1 || { cat "$tmp/build.log"; exit 1; }
"$tmp/consumer/consumer"
