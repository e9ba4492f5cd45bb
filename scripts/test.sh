#!/usr/bin/env bash
# The one test command (README.md): exactly what CI runs, in tiers.
#   0. environment: a Python virtual environment with the peers we test against
#      (tests/peers/requirements.txt: numpy, OpenCV, onnxruntime, brping, pymavlink,
#      imageio-ffmpeg, cyclonedds, rosbags, mcap, websockets, foxglove-sdk), created here if missing; from Debian gcc + linux-libc-dev
#      (the V4L2 layout test), iproute2 + util-linux (the DDS tests' private network
#      namespace, `unshare -rn`), survex (`cavern` and `dump3d` for the survey test) and
#      chromium (headless, the report test) if missing
#   1. formatting and lints, warnings as errors; the main job builds with no system library
#   2. every test of the workspace in release mode: unit tests, the OpenCV peer test and
#      the closed-loop missions in the digital twin
# A peer test that cannot run fails; it never passes quietly.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== tier 0: environment"
if ! command -v cargo >/dev/null; then
  echo "cargo is required (https://rustup.rs)" >&2
  exit 1
fi
if ! command -v python3 >/dev/null; then
  echo "python3 missing: installing it with apt-get" >&2
  apt-get update -q && apt-get install -y -q python3 python3-venv python3-pip
fi
if ! command -v cc >/dev/null 2>&1 || [ ! -f /usr/include/linux/videodev2.h ]; then
  # cavepi-v4l2's layout test compiles a C program against the kernel's videodev2.h
  echo "cc or linux/videodev2.h missing: installing gcc and linux-libc-dev with apt-get" >&2
  apt-get update -q && apt-get install -y -q gcc linux-libc-dev
fi
if ! command -v ip >/dev/null 2>&1 || ! command -v unshare >/dev/null 2>&1; then
  # the DDS tests run inside `unshare -rn` with `ip` setting up its loopback (docs/ros2.md)
  echo "ip or unshare missing: installing iproute2 and util-linux with apt-get" >&2
  apt-get update -q && apt-get install -y -q iproute2 util-linux
fi
if ! command -v cavern >/dev/null 2>&1 || ! command -v dump3d >/dev/null 2>&1; then
  # the survey test checks survey.svx with Survex's own cavern and dump3d (docs/survey.md)
  echo "cavern or dump3d missing: installing survex with apt-get" >&2
  apt-get update -q && apt-get install -y -q --no-install-recommends survex
fi
if ! command -v chromium >/dev/null 2>&1 && [ -z "${CAVEPI_CHROMIUM:-}" ]; then
  # the report test reads `cavepi report`'s page with headless Chromium (docs/report.md)
  echo "chromium missing: installing it with apt-get" >&2
  apt-get update -q && apt-get install -y -q --no-install-recommends chromium
fi
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv || { apt-get update -q && apt-get install -y -q python3-venv && python3 -m venv .venv; }
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -r tests/peers/requirements.txt
export CAVEPI_PYTHON="$PWD/.venv/bin/python"
"$CAVEPI_PYTHON" -c 'import cv2, numpy; print("peers: opencv", cv2.__version__, "numpy", numpy.__version__)'

echo "== tier 1: format and lints"
cargo fmt --all --check
cargo clippy --workspace --all-targets --release -- -D warnings
# A fresh machine has Rust and nothing else: the binary must build with pkg-config finding no
# library at all (no -dev package), as it does there.
no_pc=$(mktemp -d)
PKG_CONFIG_LIBDIR="$no_pc" PKG_CONFIG_PATH="" PKG_CONFIG_SYSROOT_DIR="" cargo build --release --locked -p cavepi --bin cavepi
rmdir "$no_pc"

echo "== tier 2: tests (release)"
cargo test --workspace --release -- --include-ignored
