#!/usr/bin/env bash
# Set up headrecon in a virtual environment at .venv in this checkout.
#
#   bash scripts/setup.sh          # runtime + dev tools (idempotent; fast when done)
#   HEADRECON_EXTRAS=ray bash scripts/setup.sh   # also Ray, for --workers / --address
#                                               # (~250 MB; docs/scale-out.md)
#
# Without Ray, batches run in this process only: --workers N (N >= 1) and --address stop
# before any work with the install command, and the Ray tests skip (under CI=true they
# fail; scripts/test.sh installs the ray extra there). Several extras: a comma list
# (HEADRECON_EXTRAS=ray,gpu).
#
# torch stays the CPU build; for a GPU see docs/scale-out.md (CUDA torch, onnxruntime-gpu).
#
# - installs the system libraries for headless OpenGL rendering (EGL + Mesa) and Chromium
#   (the viewer test's browser) when they are missing and we may use apt-get;
# - creates .venv with Python >= 3.11;
# - installs torch's CPU build first (a plain `torch` requirement would pull a multi-GB
#   CUDA build), then this package with its dev extras, in editable mode;
# - converts the MediaPipe face detector / face mesh to ONNX into the cache directory
#   (`headrecon setup-landmarks`).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
TORCH_VERSION=${HEADRECON_TORCH_VERSION:-2.13.0}

log() { printf '[setup] %s\n' "$*" >&2; }

# --- system packages (headless rendering) -----------------------------------------
need=()
for pkg in libegl1 libgl1 libgl1-mesa-dri libxrender1; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if ((${#need[@]})); then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        log "installing system packages: ${need[*]}"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
    else
        log "warning: missing system packages ${need[*]} (rendering needs them); install them with your package manager"
    fi
fi

# --- a browser for the viewer test (tests/render/test_viewer.py) -------------------
# headless Chromium opens a viewer.html and screenshots it; without one that test skips
# (and fails under CI=true). Debian's `chromium` package, where apt-get may be used.
if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1 \
    && ! command -v google-chrome >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        log "installing chromium (the viewer test's browser)"
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
            || log "warning: could not install chromium; the viewer test will skip (fail under CI=true)"
    else
        log "note: no chromium on PATH; the viewer test will skip (fail under CI=true)"
    fi
fi

# --- virtual environment --------------------------------------------------------
if [ ! -x .venv/bin/python ]; then
    "$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' \
        || { log "error: Python >= 3.11 required ($PY is $("$PY" --version 2>&1))"; exit 1; }
    log "creating .venv"
    "$PY" -m venv .venv
fi
VPY="$ROOT/.venv/bin/python"
stamp=.venv/.headrecon-setup
EXTRAS=${HEADRECON_EXTRAS:-}
want="$(sha1sum pyproject.toml | cut -c1-40) torch=$TORCH_VERSION extras=$EXTRAS"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    "$VPY" -m pip install -q --upgrade pip 2>&1 | grep -v 'is ignored' || true
    if ! "$VPY" -c "import torch" >/dev/null 2>&1; then
        log "installing torch $TORCH_VERSION (CPU build)"
        "$VPY" -m pip install -q "torch==$TORCH_VERSION" 2>&1 | grep -v 'is ignored' \
            || "$VPY" -m pip install -q torch --index-url https://download.pytorch.org/whl/cpu
    fi
    log "installing headrecon and its dependencies"
    "$VPY" -m pip install -q -e ".[dev]" 2>&1 | grep -v 'is ignored' || true
    "$VPY" -c "import headrecon, torch, kornia, cv2, onnxruntime, trimesh, pyrender, h5py" \
        || { log "error: the install did not complete"; exit 1; }
    if [ -n "$EXTRAS" ]; then
        log "installing extras: $EXTRAS"
        "$VPY" -m pip install -q -e ".[$EXTRAS]" 2>&1 | grep -v 'is ignored' || true
    fi
    # Optional: CHOLMOD (scikit-sparse) makes NICP ~6x faster than SciPy's SuperLU. It
    # needs SuiteSparse's headers; skipped quietly where they cannot be had.
    if ! dpkg -s libsuitesparse-dev >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1 \
        && [ "$(id -u)" = 0 ]; then
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsuitesparse-dev >/dev/null 2>&1 || true
    fi
    if dpkg -s libsuitesparse-dev >/dev/null 2>&1; then
        "$VPY" -m pip install -q -e ".[cholmod]" 2>&1 | grep -v 'is ignored' || true
        "$VPY" -c "import sksparse.cholmod" 2>/dev/null || log "note: scikit-sparse unavailable; NICP uses SuperLU"
    fi
    echo "$want" > "$stamp"
fi

# --- converted networks (cache directory) ----------------------------------------
if "$VPY" -c "import headrecon.cli.main as m, sys; sys.exit('landmarks' not in m.COMMAND_MODULES)" 2>/dev/null; then
    "$ROOT/.venv/bin/headrecon" setup-landmarks
fi
log "ready: $ROOT/.venv"
