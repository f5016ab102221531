#!/usr/bin/env bash
# Install semslam and what it needs, on a fresh machine or in the Docker image.
#
#   bash tools/install.sh          # the application
#   bash tools/install.sh --test   # the application and the test tools (pytest, ruff, ...)
#
# torch is installed first and explicitly: a bare `torch` requirement resolved on a machine without
# it pulls a CUDA build of several GB. The default is the CPU build (TORCH_SPEC=torch==2.13.0). A
# CUDA user installs their CUDA build of torch before running this script (it keeps an existing
# torch), or sets TORCH_SPEC / TORCH_INDEX (an extra index URL with CUDA wheels).
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
extras=""
for arg in "$@"; do
  case "$arg" in
    --test) extras="[test]" ;;
    *) echo "install.sh: error: unknown option '$arg' (use --test)" >&2; exit 2 ;;
  esac
done
pip_install() { PIP_ROOT_USER_ACTION=ignore "$PY" -m pip install --disable-pip-version-check -q "$@"; }

if ! "$PY" -c "import torch" 2>/dev/null; then
  echo "install.sh: installing ${TORCH_SPEC:-torch==2.13.0}" >&2
  # shellcheck disable=SC2086
  pip_install ${TORCH_SPEC:-torch==2.13.0} ${TORCH_INDEX:+--index-url "$TORCH_INDEX"}
fi

pip_install -e ".${extras}"
# Its metadata asks for opencv-python, which clashes with opencv-python-headless: no deps.
pip_install --no-deps orbslam3-python==2.0.0

# The binding bundles its own OpenCV but links the system's GL, EGL, X11, SM and ICE libraries: ask
# ldd which are missing (semslam.tracking.syslibs) and install their Debian packages.
pkgs=$("$PY" -m semslam.tracking.syslibs)
if [ -n "$pkgs" ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "install.sh: installing the system libraries of the ORB-SLAM3 binding:" $pkgs >&2
    apt-get update -qq
    resolved=""
    for p in $pkgs; do
      # grep reads all of it: with pipefail, `grep -q` quitting early fails the pipe (SIGPIPE)
      if apt-cache show "$p" 2>/dev/null | grep "^Package:" >/dev/null; then
        resolved="$resolved $p"
      else  # a virtual package (libglu1): its provider
        resolved="$resolved $(apt-cache showpkg "$p" | awk 'f == 1 { print $1; f = 2 } /^Reverse Provides:/ { f = 1 }')"
      fi
    done
    # shellcheck disable=SC2086
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $resolved >/dev/null
    left=$("$PY" -m semslam.tracking.syslibs --sonames)
    if [ -n "$left" ]; then
      echo "install.sh: error: the ORB-SLAM3 binding still misses:" $left >&2
      exit 1
    fi
  else
    echo "install.sh: warning: the orbslam3 tracker needs these Debian packages:" $pkgs >&2
  fi
fi
# The test suite's browser check (tests/viz/test_viz_browser.py, a slow test) opens a recording in
# rerun's web viewer in headless Chromium: Debian's chromium and its chromedriver.
if [ -n "$extras" ] && ! command -v chromedriver >/dev/null 2>&1; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "install.sh: installing chromium and chromium-driver (the viewer's browser check)" >&2
    # best effort: only that (slow, deselected by default) test needs it, and it skips without
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null) ||
      echo "install.sh: warning: chromium could not be installed; the browser check will skip" >&2
  else
    echo "install.sh: warning: the viewer's browser check needs the Debian packages chromium chromium-driver" >&2
  fi
fi
echo "install.sh: done" >&2
