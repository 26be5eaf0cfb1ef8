#!/usr/bin/env bash
# Installs whatever is missing for cslpose on a fresh Debian machine, idempotently:
#   1. Debian packages for headless OpenGL (EGL over Mesa llvmpipe, and OSMesa as a fallback), and
#      g++ (inductor's compiler for `train.compile: true` on a CPU);
#   2. a virtual environment in $VENV (default .venv);
#   3. torch: an already-installed torch is kept (a GPU user's build); otherwise torch==2.13.0
#      (a CPU wheel on these machines; an unpinned torch would pull a multi-GB CUDA build);
#   4. the package itself, editable, with the dev and onnx extras;
#   5. PyOpenGL >= 3.1.7 (OSMesa needs it; pyrender pins 3.1.0, so pip only takes it as a second step).
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

debs="libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 g++"
missing=""
for d in $debs; do
  dpkg-query -W -f='${Status}' "$d" 2>/dev/null | grep -q "install ok installed" || missing="$missing $d"
done
if [ -n "$missing" ]; then
  echo "[install] Debian packages (headless OpenGL, C++ compiler):$missing"
  if [ "$(id -u)" = "0" ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  elif command -v sudo >/dev/null; then
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $missing >/dev/null
  else
    echo "[install] please install as root: apt-get install$missing" >&2; exit 1
  fi
fi

if [ ! -x "$VENV/bin/python" ]; then
  echo "[install] creating $VENV"
  # A torch already installed for this Python (e.g. a CUDA build) is reused through system site-packages.
  if "$PYTHON" -c "import torch" >/dev/null 2>&1; then
    "$PYTHON" -m venv --system-site-packages "$VENV"
  else
    "$PYTHON" -m venv "$VENV"
  fi
fi
PIP="$VENV/bin/python -m pip"
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  echo "[install] torch==2.13.0"
  $PIP install -q "torch==2.13.0"
fi
echo "[install] cslpose and its dependencies"
$PIP install -q -e ".[dev,onnx]"
if ! "$VENV/bin/python" -c "import OpenGL, sys; v = tuple(int(x) for x in OpenGL.__version__.split('.')[:3]); sys.exit(v < (3, 1, 7))"; then
  $PIP install -q "PyOpenGL>=3.1.7" 2>&1 | grep -v "dependency conflicts\|pyrender\|requires pyopengl" || true
fi
touch "$VENV/.installed"
echo "[install] done: $VENV"
