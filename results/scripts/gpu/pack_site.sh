#!/usr/bin/env bash
# Packs what the GPU machine lacks for the mjx backend (the wheels in .whl/ and warp-lang, installed for its
# Python 3.12 into one site directory) as ONE xz tarball split into .wx1/ and .wx2/: two device calls set the
# mjx backend up instead of the four of ../shared/device/README.md (whose .wc1-.wc4 carry the 149 MB wheel):
#   call 1, carry [".wx1", ".gl"]: source results/scripts/gpu/device_site_base.sh || exit 1; <a dm-control job>
#   call 2, carry [".wx2", ".gl"]: source results/scripts/gpu/device_site.sh || exit 1; bash results/scripts/<script>
# The tarball holds everything but warp first, then warp: the first part alone unpacks to a site that runs the
# dm-control backend (device_site_base.sh), so call 1 measures something even if the machine is taken back or
# never comes again before call 2. Each part, with .gl and the working tree, stays under the 64 MiB a call
# carries. Later calls on the warm machine: export PYTHONPATH=/tmp/site:$PWD MUJOCO_GL=egl PYOPENGL_PLATFORM=egl
# usage, from the project root after ../shared/device/bundle.sh --warp: bash results/scripts/gpu/pack_site.sh [WARP_WHEEL]
# (default: the wheel re-joined from .wc1-.wc4). Takes ~4 min (xz -9 on two cores).
set -eu
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
wheel=${1:-}
if [ -z "$wheel" ]; then
  wheel=$tmp/warp_lang-1.18.0-py3-none-manylinux_2_28_x86_64.whl
  cat .wc1/part? .wc2/part? .wc3/part? .wc4/part? > "$wheel"
fi
python3 -m pip install -q --no-deps --no-index --no-compile --target "$tmp/site" --platform manylinux_2_28_x86_64 \
  --python-version 3.12 --only-binary=:all: .whl/*.whl "$wheel"
# everything but warp first (tar writes in argument order), then warp; its examples and tests (11 MB) are not
# needed to run, nor is warp-clang.so (69 MB: the LLVM that compiles Warp's CPU kernels; Warp loads it only where
# it exists, and the mjx backend runs Warp on the GPU): without it both parts fit a call beside the working tree
base=$(cd "$tmp/site" && ls -A | grep -v '^warp')
(cd "$tmp/site" && tar -cf - --exclude=warp/examples --exclude=warp/tests --exclude=warp/bin/warp-clang.so \
  $base warp_lang-*.dist-info warp) | xz -T2 -9e > "$tmp/site.tar.xz"
rm -rf .wx1 .wx2 && mkdir -p .wx1 .wx2
half=$(( ($(stat -c %s "$tmp/site.tar.xz") + 1) / 2 ))  # two equal parts: each call carries one beside the tree
head -c "$half" "$tmp/site.tar.xz" > .wx1/part0
tail -c +"$((half + 1))" "$tmp/site.tar.xz" > .wx2/part1
# the first part must hold every non-warp file whole (device_site_base.sh unpacks only those)
python3 results/scripts/gpu/site_parts.py check .wx1/part0
ls -l .wx1 .wx2
