#!/usr/bin/env bash
# Fails (exit 1) when a tracked C++ source differs from what clang-format makes of it
# (.clang-format; clang-format 14 from Debian). CI runs it (.ci/run). To fix a tree:
#   git ls-files '*.cpp' '*.h' | xargs clang-format -i
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install-deps.sh --format >/dev/null
mapfile -t files < <(git ls-files '*.cpp' '*.h')
if ! clang-format --dry-run -Werror "${files[@]}"; then
  echo "check-format: the files above are not formatted (git ls-files '*.cpp' '*.h' | xargs clang-format -i)" >&2
  exit 1
fi
echo "check-format: ${#files[@]} files formatted"
