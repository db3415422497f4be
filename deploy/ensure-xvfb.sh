#!/usr/bin/env bash
# A virtual display for sumo-gui (`actor watch`, the report's snapshots, tests/tests/watch.rs):
# Debian's xvfb (xvfb-run, Xvfb) and xauth, installed when missing and this runs as root. The
# wheel's sumo-gui needs Mesa's OpenGL (libgl1, libglu1-mesa), installed beside them.
set -euo pipefail
if command -v xvfb-run >/dev/null && command -v xauth >/dev/null; then
  echo "xvfb: using $(command -v xvfb-run)" >&2
  exit 0
fi
if [[ $(id -u) -ne 0 ]] || ! command -v apt-get >/dev/null; then
  echo "xvfb: xvfb-run is missing; install Debian's xvfb and xauth (sumo-gui's tests fail without them)" >&2
  exit 0
fi
echo "xvfb: installing Debian's xvfb, xauth and Mesa's OpenGL" >&2
apt-get update -qq
DEBIAN_FRONTEND=noninteractive apt-get install -y -qq xvfb xauth libgl1 libglu1-mesa >/dev/null
command -v xvfb-run >/dev/null || { echo "xvfb: xvfb-run did not install" >&2; exit 1; }
