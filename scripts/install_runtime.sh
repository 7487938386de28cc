#!/usr/bin/env bash
# The Docker image's build steps as a plain script: the Dockerfile's RUN lines call exactly these
# subcommands, so every step also runs (and is tested) on a machine without a Docker engine.
#
#   install_runtime.sh [--dry-run] wheels SRC_DIR WHEEL_DIR
#       builder stage: this project and its runtime dependencies ([project.dependencies] of
#       pyproject.toml; no extras, so no torch) as wheels in WHEEL_DIR.
#   install_runtime.sh [--dry-run] [--clean-apt] system-libs
#       runtime stage: Debian's headless OpenGL (needs root and apt-get).  --clean-apt drops
#       the apt lists afterwards (the image does; a developer machine keeps them).
#   install_runtime.sh [--dry-run] install WHEEL_DIR VENV
#       runtime stage: a venv without pip holding the wheels, installed offline.
#   install_runtime.sh [--dry-run] verify VENV
#       the venv imports the server, opens an OSMesa context, and has no torch.
#
# --dry-run prints the commands ("+ ..." lines on stdout) without running them.
# PYTHON (default python3) is the interpreter that builds the venv; it needs pip >= 22.3.
set -euo pipefail

# OSMesa is the renderer's default (service/rendering.py).  pyrender imports pyglet, which loads
# libGL.so.1 (libgl1 -> libglx-mesa0 -> libgl1-mesa-dri) and (pyglet 2.1.19 at least) libXrender.so.1
# (libxrender1; libX11 comes with libgl1), so those are needed even headless; libegl1 +
# libegl-mesa0 add the PYOPENGL_PLATFORM=egl alternative for ~1 MB.
GL_PACKAGES=(libosmesa6 libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libxrender1)
PROJECT=gmflow-refiner
PYTHON=${PYTHON:-python3}
DRY_RUN=0
CLEAN_APT=0

export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore PIP_NO_CACHE_DIR=1

usage() {
  sed -n '4,17p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 64
}

run() {
  printf '+ %s\n' "$*"
  if [[ $DRY_RUN == 0 ]]; then "$@"; fi
}

build_wheels() {
  local src=$1 out=$2
  run "$PYTHON" -m pip wheel --no-cache-dir --prefer-binary --wheel-dir "$out" "$src"
  # The serving image must stay torch-free: refuse a dependency set that drags torch in.
  if [[ $DRY_RUN == 0 ]] && compgen -G "$out/torch-*.whl" >/dev/null; then
    echo "error: torch ended up among the runtime wheels in $out" >&2
    exit 1
  fi
}

install_system_libs() {
  run apt-get update -qq
  run env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${GL_PACKAGES[@]}"
  if [[ $CLEAN_APT == 1 ]]; then
    run apt-get clean
    run rm -rf /var/lib/apt/lists/*
  fi
}

install_venv() {
  local wheels=$1 venv=$2
  # No pip inside the venv (smaller image); the outer pip installs into it with --python.
  run "$PYTHON" -m venv --without-pip "$venv"
  run "$PYTHON" -m pip --python "$venv/bin/python" install --no-cache-dir --no-index \
    --find-links "$wheels" "$PROJECT"
}

verify_venv() {
  local venv=$1
  run env PYOPENGL_PLATFORM=osmesa "$venv/bin/python" -c "
import importlib.util, sys
import service.server, service.healthprobe, pyrender
pyrender.OffscreenRenderer(8, 8).delete()
sys.exit('torch is importable in the runtime venv' if importlib.util.find_spec('torch') else 0)"
}

main() {
  while [[ $# -gt 0 && $1 == --* ]]; do
    case $1 in
      --dry-run) DRY_RUN=1 ;;
      --clean-apt) CLEAN_APT=1 ;;
      *) usage ;;
    esac
    shift
  done
  [[ $# -ge 1 ]] || usage
  local cmd=$1
  shift
  case $cmd in
    wheels) [[ $# -eq 2 ]] || usage; build_wheels "$1" "$2" ;;
    system-libs) [[ $# -eq 0 ]] || usage; install_system_libs ;;
    install) [[ $# -eq 2 ]] || usage; install_venv "$1" "$2" ;;
    verify) [[ $# -eq 1 ]] || usage; verify_venv "$1" ;;
    *) usage ;;
  esac
}

main "$@"
