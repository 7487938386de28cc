#!/usr/bin/env bash
# The container image built from the project's Dockerfile and tested for real, without a Docker
# engine: buildah (vfs storage, chroot isolation, no daemon) on a stand-in for
# python:3.11-slim-bookworm made from Debian's own packages, for machines that cannot pull
# from a container registry.
#
#   scripts/image.sh [--dry-run] [--rebuild-base] VERB...
#     base   the stand-in base: debootstrap bookworm --variant=minbase plus Debian's python3.11,
#            python3-pip and python3-venv, laid out like the official image where the
#            Dockerfile relies on it; built once, then kept in buildah's storage
#     build  the Dockerfile, unchanged, with `buildah bud --format docker` on that base (builds
#            the base first when it is missing)
#     test   runs the built image as written (its entrypoint, its user) and checks it from
#            inside and from the host; writes the report (REPORT, and .json beside it)
#
# --dry-run prints the commands ("+ ..." lines on stdout) without running them.
# --rebuild-base builds the stand-in base again even when it is cached.
#
# Environment:
#   GMFLOW_IMAGE_CACHE  buildah's storage and the base's root filesystem (/var/tmp/gmflow-image)
#   IMAGE               the image built and tested (gmflow-refiner:0.1.0)
#   BASE_IMAGE          the stand-in base's name (localhost/gmflow-python-standin:3.11-slim-bookworm)
#   DEBIAN_MIRROR       the mirror debootstrap installs from (empty: debootstrap's default)
#   CA_BUNDLE           the host's CA bundle, bind-mounted read-only over the build's own during
#                       its RUN steps (never into a layer), so that pip inside the build trusts
#                       what the host trusts, a TLS-inspecting proxy included
#                       (/etc/ssl/certs/ca-certificates.crt where it exists; empty: none)
#   PYTHON              the interpreter of the host-side checks (.venv/bin/python)
#   REPORT              the test report (docs/results/deployment/image_build.md)
# Needs root, buildah and debootstrap (Debian: apt-get install buildah debootstrap).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${GMFLOW_IMAGE_CACHE:-/var/tmp/gmflow-image}
IMAGE=${IMAGE:-gmflow-refiner:0.1.0}
BASE_IMAGE=${BASE_IMAGE:-localhost/gmflow-python-standin:3.11-slim-bookworm}
DEBIAN_MIRROR=${DEBIAN_MIRROR:-}
HOST_CA_BUNDLE=/etc/ssl/certs/ca-certificates.crt
CA_BUNDLE=${CA_BUNDLE-$([[ -f $HOST_CA_BUNDLE ]] && echo "$HOST_CA_BUNDLE")}
PYTHON=${PYTHON:-$ROOT/.venv/bin/python}
REPORT=${REPORT:-$ROOT/docs/results/deployment/image_build.md}
SUITE=bookworm  # as the Dockerfile's base: the Debian release decides the renderer's Mesa
# Debian's python3.11 with pip and venv (the Dockerfile runs `python3 -m pip` and
# `python3 -m venv`); ca-certificates, netbase and tzdata are in the official image too.
BASE_PACKAGES=python3.11,python3-pip,python3-venv,ca-certificates,netbase,tzdata
# The official image's PATH: its python, python3, pip and pip3 live in /usr/local/bin.
BASE_PATH=/usr/local/bin:/usr/local/sbin:/usr/sbin:/usr/bin:/sbin:/bin
CONTAINER=gmflow-image-test
HEALTHY_WITHIN_S=120  # the HEALTHCHECK's start period (60 s) plus its retries, with slack
DRY_RUN=0
REBUILD_BASE=0

usage() {
  sed -n '2,27p' "$0" | sed 's/^# \{0,1\}//' >&2
  exit 64
}

# Commands print on fd 3 (stdout), so that `capture` can print them inside $(...) too.
exec 3>&1

run() {
  printf '+ %s\n' "$*" >&3
  if [[ $DRY_RUN == 0 ]]; then "$@"; fi
}

# run, returning the command's stdout; PLACEHOLDER stands in for it in a dry run.
capture() {
  local placeholder=$1
  shift
  printf '+ %s\n' "$*" >&3
  if [[ $DRY_RUN == 0 ]]; then "$@"; else printf '%s\n' "$placeholder"; fi
}

# run, with its stdout written to FILE.
run_to() {
  local file=$1
  shift
  printf '+ %s > %s\n' "$*" "$file" >&3
  if [[ $DRY_RUN == 0 ]]; then "$@" >"$file"; fi
}

BUILDAH=(buildah --root "$CACHE/storage" --runroot "$CACHE/run" --storage-driver vfs)
BASE_READY=0  # set once this run has built or found the base

image_exists() {
  [[ $DRY_RUN == 0 ]] && "${BUILDAH[@]}" images --quiet "$1" >/dev/null 2>&1
}

# ----------------------------------------------------------------------------- base

debootstrap_rootfs() {
  local rootfs=$1
  run rm -rf "$rootfs"
  # shellcheck disable=SC2086  # an empty mirror is no argument: debootstrap's default
  run debootstrap --variant=minbase --include="$BASE_PACKAGES" "$SUITE" "$rootfs" $DEBIAN_MIRROR
}

# Where the Dockerfile relies on python:3.11-slim-bookworm: python/python3/pip/pip3 on PATH in
# /usr/local/bin, pip free to install (that image has no EXTERNALLY-MANAGED marker), the
# point-release updates in its apt sources, no apt lists or package cache left behind.
lay_out_like_official_image() {
  local rootfs=$1
  run ln -sf /usr/bin/python3.11 "$rootfs/usr/local/bin/python"
  run ln -sf /usr/bin/python3.11 "$rootfs/usr/local/bin/python3"
  run ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip"
  run ln -sf /usr/bin/pip3 "$rootfs/usr/local/bin/pip3"
  run rm -f "$rootfs/usr/lib/python3.11/EXTERNALLY-MANAGED"
  run sed -i -e "p; s/ $SUITE / $SUITE-updates /" "$rootfs/etc/apt/sources.list"
  run find "$rootfs/var/lib/apt/lists" "$rootfs/var/cache/apt" -type f -delete
}

python_version_in() {
  local rootfs=$1
  capture 3.11 dpkg-query --admindir="$rootfs/var/lib/dpkg" --showformat='${Version}' --show python3.11 \
    | sed 's/-.*//'
}

commit_rootfs_as_image() {
  local rootfs=$1 version ctr mnt
  version=$(python_version_in "$rootfs")
  ctr=$(capture '<base-container>' "${BUILDAH[@]}" from scratch)
  mnt=$(capture '<base-mount>' "${BUILDAH[@]}" mount "$ctr")
  printf '+ %s\n' "tar -C $rootfs --exclude=./proc/* --exclude=./sys/* --exclude=./dev/* -c . | tar -C $mnt -x --numeric-owner" >&3
  if [[ $DRY_RUN == 0 ]]; then
    tar -C "$rootfs" --exclude='./proc/*' --exclude='./sys/*' --exclude='./dev/*' -c . | tar -C "$mnt" -x --numeric-owner
  fi
  run "${BUILDAH[@]}" unmount "$ctr"
  run "${BUILDAH[@]}" config --os linux --arch amd64 --env "PATH=$BASE_PATH" --env LANG=C.UTF-8 \
    --env "PYTHON_VERSION=$version" --cmd python3 \
    --label "org.opencontainers.image.description=stand-in for python:3.11-slim-bookworm (Debian packages)" "$ctr"
  run "${BUILDAH[@]}" commit --format docker --rm "$ctr" "$BASE_IMAGE"
}

build_base() {
  if [[ $BASE_READY == 1 ]] || { [[ $REBUILD_BASE == 0 ]] && image_exists "$BASE_IMAGE"; }; then
    echo "stand-in base $BASE_IMAGE is ready (--rebuild-base builds it again)"
    BASE_READY=1
    return
  fi
  local rootfs=$CACHE/base-rootfs
  run mkdir -p "$CACHE"
  debootstrap_rootfs "$rootfs"
  lay_out_like_official_image "$rootfs"
  commit_rootfs_as_image "$rootfs"
  run rm -rf "$rootfs"
  BASE_READY=1
}

# ----------------------------------------------------------------------------- build

build_image() {
  build_base
  local ca=()
  # Debian's pip and apt read the system bundle, at the same path in the base.
  if [[ -n $CA_BUNDLE ]]; then ca=(--volume "$CA_BUNDLE:$HOST_CA_BUNDLE:ro"); fi
  # --format docker: the OCI format has no HEALTHCHECK and would drop it.  --pull=never: the
  # base is local.  --layers: one layer per instruction, as `docker build` makes them.
  # --no-cache: Debian bookworm's buildah (1.28) reuses a cached `RUN --mount=type=bind,from=<stage>`
  # layer even when that stage changed (containers/buildah#4522 and #6609, fixed upstream in
  # 2026), which kept the previous build's wheels here; so every build runs every step (the base
  # image stays cached).
  run "${BUILDAH[@]}" bud --format docker --isolation chroot --layers --no-cache --force-rm --pull=never \
    "${ca[@]}" --build-arg "PYTHON_IMAGE=$BASE_IMAGE" --tag "$IMAGE" --file "$ROOT/Dockerfile" "$ROOT"
  # The intermediate images are never reused (--no-cache) and, with vfs, each holds a full copy
  # of its filesystem: drop them (the base and the image are tagged, so they stay).
  run "${BUILDAH[@]}" rmi --prune
}

# ----------------------------------------------------------------------------- test

WORK=""
CTR=""
SERVE_RUN_PID=""

# An image config value as words (a JSON list of strings), read with the host's python3.
config_words() {
  local field=$1
  if [[ $DRY_RUN == 1 ]]; then
    [[ $field != Healthcheck.Test ]] || echo CMD
    echo "<$field>"
    return
  fi
  python3 -c '
import json, sys
config = json.load(open(sys.argv[1]))["Docker"]["config"]
value = config
for key in sys.argv[2].split("."):
    value = (value or {}).get(key)
sys.stdout.write("".join(word + "\n" for word in value or []))' "$WORK/inspect.json" "$field"
}

start_container() {
  run_to "$WORK/inspect.json" "${BUILDAH[@]}" inspect --type image "$IMAGE"
  run "${BUILDAH[@]}" rm "$CONTAINER" 2>/dev/null || true
  CTR=$(capture "$CONTAINER" "${BUILDAH[@]}" from --pull=never --name "$CONTAINER" "$IMAGE")
  local entrypoint cmd
  mapfile -t entrypoint < <(config_words Entrypoint)
  mapfile -t cmd < <(config_words Cmd)
  # The entrypoint and command as the image has them, as the image's user (buildah run uses
  # the configured USER), on the host's network (chroot isolation has no network namespace).
  printf '+ %s &\n' "${BUILDAH[*]} run --isolation chroot $CTR -- ${entrypoint[*]} ${cmd[*]}" >&3
  if [[ $DRY_RUN == 0 ]]; then
    "${BUILDAH[@]}" run --isolation chroot "$CTR" -- "${entrypoint[@]}" "${cmd[@]}" >"$WORK/serve.log" 2>&1 &
    SERVE_RUN_PID=$!
  fi
}

# Whether process PID runs `gmflow serve` itself (the console script, under its interpreter
# or not), rather than a buildah process that merely has those words among its arguments.
is_serve_process() {
  local pid=$1 argv i
  mapfile -d '' argv <"/proc/$pid/cmdline" 2>/dev/null || return 1
  [[ ${argv[0]:-} != *buildah* ]] || return 1
  for ((i = 0; i + 1 < ${#argv[@]} && i < 2; i++)); do
    [[ ${argv[i]##*/} == gmflow && ${argv[i + 1]} == serve ]] && return 0
  done
  return 1
}

# The entrypoint's process: the descendant of `buildah run` that is `gmflow serve`.
serve_pid() {
  [[ $DRY_RUN == 0 ]] || { echo '<serve-pid>'; return; }
  local pids=("$SERVE_RUN_PID") pid child
  while [[ ${#pids[@]} -gt 0 ]]; do
    pid=${pids[0]}
    pids=("${pids[@]:1}")
    if is_serve_process "$pid"; then
      echo "$pid"
      return
    fi
    for child in $(cat /proc/"$pid"/task/*/children 2>/dev/null); do pids+=("$child"); done
  done
  return 1
}

# Docker's health check, done by hand (buildah runs none): the image's own Healthcheck.Test,
# run inside the container every 2 s until it passes.
wait_for_healthcheck() {
  local test_words start
  mapfile -t test_words < <(config_words Healthcheck.Test)
  [[ ${test_words[0]:-} == CMD ]] || { echo "error: Healthcheck.Test is not an exec-form CMD: ${test_words[*]}" >&2; return 1; }
  printf '+ %s\n' "${BUILDAH[*]} run --isolation chroot $CTR -- ${test_words[*]:1}  (every 2 s, up to $HEALTHY_WITHIN_S s)" >&3
  [[ $DRY_RUN == 0 ]] || return 0
  start=$SECONDS
  until "${BUILDAH[@]}" run --isolation chroot "$CTR" -- "${test_words[@]:1}" >"$WORK/healthcheck.log" 2>&1; do
    kill -0 "$SERVE_RUN_PID" 2>/dev/null || { echo "error: the server exited:" >&2; cat "$WORK/serve.log" >&2; return 1; }
    ((SECONDS - start < HEALTHY_WITHIN_S)) || { echo "error: unhealthy after $HEALTHY_WITHIN_S s" >&2; return 1; }
    sleep 2
  done
  fact healthcheck_command "${test_words[*]:1}"
  fact healthcheck_passed_after_s "$((SECONDS - start))"
}

fact() {
  [[ $DRY_RUN == 0 ]] && printf '%s=%s\n' "$1" "$2" >>"$WORK/facts.env"
  return 0
}

# What the image holds, read from its mounted filesystem: no compiler (program or Debian
# package), no torch.
check_contents() {
  local mnt compilers torch
  mnt=$(capture '<mount>' "${BUILDAH[@]}" mount "$CTR")
  compilers=$(capture '' find "$mnt/usr/bin" "$mnt/usr/local/bin" "$mnt/opt/venv/bin" \
    \( -name gcc -o -name 'gcc-[0-9]*' -o -name cc -o -name c++ -o -name g++ -o -name clang \) -print)
  torch=$(capture '' find "$mnt/opt/venv" "$mnt/usr/lib/python3" "$mnt/usr/local/lib" -maxdepth 5 \
    \( -name torch -o -name 'libtorch*' \) -print)
  compilers+=$(capture '' dpkg-query --admindir="$mnt/var/lib/dpkg" --showformat='${Package}\n' --show \
    | { grep -E '^((gcc|g\+\+|cpp|clang)(-[0-9.]+)?|build-essential)$' || true; } | sed 's/^/package:/')
  run "${BUILDAH[@]}" unmount "$CTR"
  fact compilers "$(echo ${compilers//$mnt/})"
  fact torch_files "${torch//$mnt/}"
  fact torch_importable "$(capture None "${BUILDAH[@]}" run --isolation chroot "$CTR" -- python -c \
    'import importlib.util; print(importlib.util.find_spec("torch"))')"
  # warm-up wrote one contour-template file per demo object into the image's template cache
  fact template_files "$(capture 0 "${BUILDAH[@]}" run --isolation chroot "$CTR" -- python -c \
    'import glob, os; print(len(glob.glob(os.environ["GMFLOW_TEMPLATE_CACHE"] + "/*.npz")))')"
  fact demo_objects "$(capture 0 "${BUILDAH[@]}" run --isolation chroot "$CTR" -- python -c \
    'import glob, os; print(len(glob.glob(os.environ["GMFLOW_HOME"] + "/objects/demo/*.ply")))')"
}

check_from_host() {
  run env PYOPENGL_PLATFORM=osmesa "$PYTHON" -m scripts.image_check probe --output "$WORK/probe.json"
}

check_user() {
  local pid
  pid=$(serve_pid)
  [[ $DRY_RUN == 0 ]] || return 0
  fact serve_uid "$(awk '/^Uid:/ {print $2}' "/proc/$pid/status")"
  fact serve_gid "$(awk '/^Gid:/ {print $2}' "/proc/$pid/status")"
}

# SIGTERM to the entrypoint's process: it drains and exits 0 (buildah run passes the code on).
sigterm_drains() {
  local pid start code=0
  pid=$(serve_pid)
  run kill -TERM "$pid"
  [[ $DRY_RUN == 0 ]] || return 0
  start=$(date +%s.%N)
  wait "$SERVE_RUN_PID" || code=$?
  SERVE_RUN_PID=""
  fact sigterm_exit_code "$code"
  fact sigterm_exit_after_s "$(python3 -c "import sys; print(round($(date +%s.%N) - $start, 2))")"
}

stop_container() {
  if [[ -n $SERVE_RUN_PID ]] && kill -0 "$SERVE_RUN_PID" 2>/dev/null; then
    local pid
    pid=$(serve_pid) && kill -KILL "$pid" 2>/dev/null
    wait "$SERVE_RUN_PID" 2>/dev/null || true
  fi
  if [[ -n $CTR ]]; then run "${BUILDAH[@]}" rm "$CTR" >/dev/null; fi
  CTR=""
}

# The layers as a registry would receive them (gzip-compressed): their sizes go in the report.
push_to_directory() {
  run "${BUILDAH[@]}" push --quiet "$IMAGE" "dir:$WORK/pushed"
}

write_report() {
  run "$PYTHON" -m scripts.image_check report --work "$WORK" --image "$IMAGE" --base "$BASE_IMAGE" \
    --storage "$CACHE/storage" --command "$COMMAND" --output "$REPORT"
  run rm -rf "$WORK"
}

test_image() {
  WORK=$(capture '<work>' mktemp -d "${TMPDIR:-/tmp}/gmflow-image-test.XXXXXX")
  trap stop_container EXIT
  start_container
  wait_for_healthcheck
  check_user
  check_from_host
  check_contents
  sigterm_drains
  stop_container
  push_to_directory
  write_report
}

# ----------------------------------------------------------------------------- main

main() {
  COMMAND="scripts/image.sh $*"
  while [[ $# -gt 0 && $1 == --* ]]; do
    case $1 in
      --dry-run) DRY_RUN=1 ;;
      --rebuild-base) REBUILD_BASE=1 ;;
      *) usage ;;
    esac
    shift
  done
  [[ $# -ge 1 ]] || usage
  local verb
  for verb in "$@"; do
    case $verb in base | build | test) ;; *) usage ;; esac
  done
  for verb in "$@"; do
    case $verb in
      base) build_base ;;
      build) build_image ;;
      test) test_image ;;
    esac
  done
}

main "$@"
