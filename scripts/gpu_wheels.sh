#!/usr/bin/env bash
# Run HERE (with the package registry) before a lent-GPU session: the device image has CUDA
# PyTorch, numpy, hypothesis and pytest but none of the USD / mesh / image libraries, and no
# network. This downloads them as Python 3.12 manylinux wheels into .whl/ (git-ignored), which
# `device` carries and scripts/gpu_check.sh installs.
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude 2>/dev/null || echo '/.whl/' >> .git/info/exclude
platforms=()
for n in 17 27 28 31 34; do platforms+=(--platform "manylinux_2_${n}_x86_64"); done
platforms+=(--platform manylinux2014_x86_64)
for spec in usd-core trimesh xatlas OpenImageIO embreex fast-simplification; do
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    "${platforms[@]}" -d .whl "$spec"
done
ls -la .whl
