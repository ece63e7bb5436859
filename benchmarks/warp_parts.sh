#!/usr/bin/env bash
# Fetches warp-lang, the one package MJX's Warp implementation (mjx.put_model(..., impl="warp"), MuJoCo Warp bundled
# in mujoco-mjx) needs beyond ../shared/gpu/fetch_wheels.sh's wheels, and splits its wheel (149 MB, over a command's
# 64 MiB carry) into parts of PART_MB (default 40) under .warp/ (kept out of git). On the GPU machine, carry one part
# a call while it stays warm (ignored paths already there are kept), then join and install them:
#   bash benchmarks/warp_parts.sh                      # here: .warp/1 (with NAME and SHA256), .warp/2, ...
#   carry [".whl", ".gpu", ".warp/1"], then [".warp/2"], ...; there, after the last:
#   cat .warp/*/part > /tmp/$(cat .warp/1/NAME) && (cd /tmp && sha256sum -c "$OLDPWD/.warp/1/SHA256") \
#     && python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/$(cat .warp/1/NAME)
set -euo pipefail
top=$(git rev-parse --show-toplevel)
cd "$top"
grep -qxF '/.warp/' .git/info/exclude 2>/dev/null || echo '/.warp/' >> .git/info/exclude
version=${WARP_VERSION:-1.18.0}  # mujoco-mjx 3.17.0's [warp] extra pins warp-lang==1.18.0
rm -rf .warp /tmp/warp_dl && mkdir -p .warp /tmp/warp_dl
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 -d /tmp/warp_dl "warp-lang==$version"
wheel=$(ls /tmp/warp_dl/*.whl)
split -b "${PART_MB:-40}M" -d -a 2 "$wheel" /tmp/warp_dl/part.
i=0
for p in /tmp/warp_dl/part.*; do
  i=$((i + 1)); mkdir -p ".warp/$i"; mv "$p" ".warp/$i/part"
done
basename "$wheel" > .warp/1/NAME
(cd /tmp/warp_dl && sha256sum "$(basename "$wheel")") > .warp/1/SHA256
rm -rf /tmp/warp_dl
echo "$(cat .warp/1/NAME): $i parts of at most ${PART_MB:-40} MB under .warp/"
