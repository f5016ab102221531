#!/usr/bin/env bash
# Install semslam and what it needs, on a fresh machine or in the Docker image.
#
#   bash tools/install.sh          # the application
#   bash tools/install.sh --test   # the application and the test tools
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

# The ORB-SLAM3 binding bundles its own OpenCV but links the system's GL and X11 libraries.
missing=""
for lib in libGL.so.1 libGLX.so.0 libGLU.so.1 libX11.so.6 libXext.so.6; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || missing="yes"
done
if [ -n "$missing" ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "install.sh: installing the system libraries of the ORB-SLAM3 binding" >&2
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libgl1 libglx0 libglu1-mesa libx11-6 libxext6 >/dev/null
  else
    echo "install.sh: warning: install libgl1 libglx0 libglu1-mesa libx11-6 libxext6 for the orbslam3 tracker" >&2
  fi
fi

pip_install -e ".${extras}"
# Its metadata asks for opencv-python, which clashes with opencv-python-headless: no deps.
pip_install --no-deps orbslam3-python==2.0.0
echo "install.sh: done" >&2
