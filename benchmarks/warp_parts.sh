#!/usr/bin/env bash
# Fetches warp-lang, the one package MJX's Warp implementation (mjx.put_model(..., impl="warp"), MuJoCo Warp bundled
# in mujoco-mjx) needs beyond ../shared/gpu/fetch_wheels.sh's wheels, and splits its wheel (150 MB, over a command's
# 64 MiB carry) into parts of PART_MB (default 30) under .warp/ (kept out of git). WARP_VERSION (default 1.20.0) is the
# one the GPU's mujoco-mjx pins: 1.20.0 for 4.2.0 (`MUJOCO_VERSION=4.2.0 MJX_VERSION=4.2.0 fetch_wheels.sh`, the CPU
# machines' versions), 1.18.0 for fetch_wheels.sh's default 3.17.0. On the GPU machine a call's ignored paths do not
# survive into the next call, so each call carries one part and copies it out of the tree; the last joins them:
#   bash benchmarks/warp_parts.sh                                  # here: .warp/1 (with NAME and SHA256), .warp/2, ...
#   carry [".whl", ".gpu", ".warp/1"]:  mkdir -p /tmp/warp && cp .warp/1/* /tmp/warp/ && mv /tmp/warp/part /tmp/warp/part1
#   carry [".warp/K"]:                  cp .warp/K/part /tmp/warp/partK
#   after the last:  cd /tmp/warp && cat part? > /tmp/$(cat NAME) && (cd /tmp && sha256sum -c /tmp/warp/SHA256) \
#     && python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site /tmp/$(cat NAME)
set -euo pipefail
top=$(git rev-parse --show-toplevel)
cd "$top"
grep -qxF '/.warp/' .git/info/exclude 2>/dev/null || echo '/.warp/' >> .git/info/exclude
version=${WARP_VERSION:-1.20.0}  # mujoco-mjx 4.2.0's [warp] extra pins warp-lang==1.20.0 (3.17.0: 1.18.0)
rm -rf .warp /tmp/warp_dl && mkdir -p .warp /tmp/warp_dl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d /tmp/warp_dl "warp-lang==$version"
wheel=$(ls /tmp/warp_dl/*.whl)
split -b "${PART_MB:-30}M" -d -a 2 "$wheel" /tmp/warp_dl/part.
i=0
for p in /tmp/warp_dl/part.*; do
  i=$((i + 1)); mkdir -p ".warp/$i"; mv "$p" ".warp/$i/part"
done
basename "$wheel" > .warp/1/NAME
(cd /tmp/warp_dl && sha256sum "$(basename "$wheel")") > .warp/1/SHA256
rm -rf /tmp/warp_dl
echo "$(cat .warp/1/NAME): $i parts of at most ${PART_MB:-30} MB under .warp/"
