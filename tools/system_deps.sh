#!/usr/bin/env bash
# open3d needs libusb-1.0, libGL and libEGL at import time. Install them with apt-get when we are root and
# they are missing; otherwise say in one line what to install. Exits non-zero only when they stay missing.
# The viewer's browser test wants Chromium and its driver: installed the same way when we are root, optional
# (the test skips, saying why, where they are not).
set -euo pipefail
if ! command -v chromedriver >/dev/null && [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing Chromium for the viewer's browser test (optional)"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
     chromium chromium-driver >/dev/null) || echo "could not install chromium; the browser test will skip" >&2
fi
missing=()
for lib in libusb-1.0.so.0:libusb-1.0-0 libGL.so.1:libgl1 libEGL.so.1:libegl1; do
  so=${lib%%:*}; pkg=${lib##*:}
  ldconfig -p 2>/dev/null | grep -q "$so" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
  echo "installing system libraries for open3d: ${missing[*]}"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
else
  echo "open3d needs system libraries: run 'sudo apt-get install ${missing[*]}' (or your distribution's equivalent)" >&2
  exit 1
fi
