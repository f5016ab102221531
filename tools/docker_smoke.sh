#!/usr/bin/env bash
# Build the headless image from the Dockerfile and run its default command (the orbslam3 tracker)
# on the embedded synthetic/small scene, with a host folder mounted as /runs; then check the run
# folder it wrote.
#
#   bash tools/docker_smoke.sh [--runs DIR] [--max-frames N] [--keep-image]
#
# With a Docker engine (`docker info` answers) it uses docker and the Dockerfile's default base.
# Without one it uses Debian's buildah and podman (apt-get install buildah podman runc debootstrap)
# on a base image bootstrapped from Debian's archive with debootstrap, because the official base
# images cannot be pulled everywhere (it is cached as a tar under $SEMSLAM_CACHE/docker). pip inside
# the build reaches the same index as pip here: the host's pip settings (`pip config list` and the
# PIP_* environment) are written to a pip.conf mounted into the build, with every local file or
# folder they name mounted read-only at the same path. Nothing is hard-coded.
set -euo pipefail
cd "$(dirname "$0")/.."

runs=""
max_frames=""
keep=0
while [ $# -gt 0 ]; do
  case "$1" in
    --runs) runs="$2"; shift 2 ;;
    --max-frames) max_frames="$2"; shift 2 ;;
    --keep-image) keep=1; shift ;;
    *) echo "docker_smoke.sh: error: unknown option '$1' (use --runs DIR, --max-frames N, --keep-image)" >&2; exit 2 ;;
  esac
done

image=localhost/semslam:smoke
base=localhost/semslam-base:bookworm
cache=${SEMSLAM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/semslam}/docker
mkdir -p "$cache"
work=$(mktemp -d "${TMPDIR:-/tmp}/semslam-docker.XXXXXX")
trap 'rm -rf "$work"' EXIT
[ -n "$runs" ] || runs="$work/runs"
mkdir -p "$runs"
runs=$(cd "$runs" && pwd)
say() { echo "docker_smoke.sh: $*" >&2; }
die() { say "error: $*"; exit 1; }

if command -v docker >/dev/null 2>&1 && docker info >/dev/null 2>&1; then
  engine=docker
else
  engine=podman
  missing=""
  for tool in buildah podman runc debootstrap; do command -v "$tool" >/dev/null 2>&1 || missing="$missing $tool"; done
  [ -z "$missing" ] || die "no Docker engine, and no$missing for the daemonless route (apt-get install buildah podman runc debootstrap)"
  [ "$(id -u)" = 0 ] || die "the daemonless route (debootstrap, buildah with runc) needs root"
fi

# --- pip settings of this host, for the build --------------------------------------------------
# `pip config list` gives lines like  global.find-links='/opt/wheels'  and  :env:.cert='...'.
pipconf="$work/pip.conf"
mounts=()
declare -A seen=()
add_mount() {  # a local path named by a pip setting, mounted read-only at the same path
  local p="$1"
  p=${p#file://}
  p=${p%/}
  case "$p" in /*) ;; *) return 0 ;; esac
  # a PEP 503 index folder links its files relative to itself (../../files/...): mount its parent
  [ "$(basename "$p")" = simple ] && p=$(dirname "$p")
  [ -e "$p" ] || return 0
  [ -n "${seen[$p]:-}" ] && return 0
  seen[$p]=1
  mounts+=(-v "$p:$p:ro")
}
{
  echo "[global]"
  python3 -m pip config list 2>/dev/null | sed -E "s/^[^.]*\.([a-z-]+)='(.*)'$/\1=\2/" | sort -u -t= -k1,1 |
    while IFS='=' read -r key value; do
      case "$key" in
        index-url|extra-index-url|find-links|cert|client-cert|constraint|trusted-host|timeout|default-timeout)
          echo "$key = $value" ;;
      esac
    done
} > "$pipconf"
while IFS=' = ' read -r key value; do
  case "$key" in
    index-url|extra-index-url|find-links|cert|client-cert|constraint)
      for v in $value; do add_mount "$v"; done ;;
  esac
done < <(sed -n 's/ = / /p' "$pipconf")
# a constraint file may name the files beside it
for c in $(sed -n 's/^constraint = //p' "$pipconf"); do add_mount "$(dirname "$c")"; done
say "pip settings for the build: $(grep -c ' = ' "$pipconf") from this host, $((${#mounts[@]} / 2)) read-only mounts"

build_args=()
# The Dockerfile takes torch from PyTorch's CPU index by default. Where this host's pip settings
# name where packages come from, the build takes torch from there too, like install.sh here.
if grep -q -E '^(index-url|extra-index-url|find-links) = ' "$pipconf"; then
  build_args+=(--build-arg "TORCH_INDEX=")
fi

# --- base image ---------------------------------------------------------------------------------
if [ "$engine" = podman ]; then
  if ! podman image exists "$base"; then
    tarball="$cache/bookworm-python3.tar"
    if [ ! -s "$tarball" ]; then
      mirror=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
      say "bootstrapping a Debian bookworm base with python3 from $mirror (a few minutes, once)"
      root="$work/rootfs"
      debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates \
        bookworm "$root" "$mirror" > "$work/debootstrap.log" 2>&1 ||
        { tail -5 "$work/debootstrap.log" >&2; die "debootstrap failed (log above)"; }
      ln -sf python3 "$root/usr/bin/python"
      # the image is the environment: pip may install into the system Python
      rm -f "$root"/usr/lib/python3*/EXTERNALLY-MANAGED
      rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/*
      tar -C "$root" -cf "$tarball.part" . && mv "$tarball.part" "$tarball"
      rm -rf "$root"
    fi
    podman import "$tarball" "$base" >/dev/null
  fi
  build_args+=(--build-arg "BASE_IMAGE=$base")
fi

# --- build ---------------------------------------------------------------------------------------
say "building $image with $engine"
t0=$(date +%s)
if [ "$engine" = docker ]; then
  # docker build cannot mount host folders: it uses the Dockerfile's own pip settings
  docker build -t "$image" . > "$work/build.log" 2>&1 || { tail -20 "$work/build.log" >&2; die "docker build failed"; }
else
  # SHELL needs the docker format; crun fails on some cgroup setups, runc works
  buildah bud --format docker --runtime runc --network host --layers=false \
    -v "$pipconf:/etc/pip.conf:ro" "${mounts[@]}" "${build_args[@]}" -t "$image" . > "$work/build.log" 2>&1 ||
    { tail -20 "$work/build.log" >&2; die "buildah bud failed (log above)"; }
fi
t1=$(date +%s)
size=$($engine image inspect "$image" --format '{{.Size}}')
say "built in $((t1 - t0)) s, image size $((size / 1000000)) MB"

# --- run the default command on the small scene ------------------------------------------------
run_args=(--rm -v "$runs:/runs")
[ "$engine" = podman ] && run_args=(--runtime runc --ulimit nofile=20000:20000 --ulimit nproc=32768:32768 "${run_args[@]}")
# --network none: the run needs no network (its queues are on loopback and IPC)
cmd=(--dataset synthetic/small --output /runs/smoke)
[ -n "$max_frames" ] && cmd+=(--max-frames "$max_frames")
say "running: $engine run $image ${cmd[*]} (the image's default tracker)"
t2=$(date +%s)
set +e
if [ "$engine" = docker ]; then
  docker run --network none "${run_args[@]}" "$image" "${cmd[@]}" > "$work/run.out" 2>&1
else
  podman run --network none "${run_args[@]}" "$image" "${cmd[@]}" > "$work/run.out" 2>&1
fi
rc=$?
set -e
t3=$(date +%s)
cp "$work/run.out" "$runs/smoke.out" 2>/dev/null || true
tail -8 "$work/run.out" >&2
[ "$rc" = 0 ] || die "the image's default command exited with $rc after $((t3 - t2)) s (output in $runs/smoke.out)"

# --- the run folder ------------------------------------------------------------------------------
folder="$runs/smoke"
for f in config.yaml run.log processes.json trajectory.txt frames.txt keyframes.txt metrics.json mesh.ply; do
  [ -s "$folder/$f" ] || die "the run folder lacks $f ($folder)"
done
leftover=$(find "$folder" -name '*.tmp' -o -name '*.part' | head -3)
[ -z "$leftover" ] || die "temporary files left in the run folder: $leftover"
grep -q "tracker orbslam3;" "$folder/run.log" || die "the run did not use the orbslam3 tracker ($folder/run.log)"
python3 - "$folder/metrics.json" <<'PY' || die "metrics.json is incomplete ($folder)"
import json, sys
m = json.load(open(sys.argv[1]))
run = m["run"]
assert run["frames"] > 0 and run["tracked"] > 0 and run["keyframes"] > 0, run
assert not run["interrupted"] and run["restarts"] == 0, run
assert "depth_l1_cm" in m.get("heldout", {}) and "accuracy_cm" in m.get("mesh", {}), sorted(m)
print(f"docker_smoke.sh: run folder complete: {run['tracked']}/{run['frames']} frames tracked by orbslam3, "
      f"{run['keyframes']} keyframes, held-out depth L1 {m['heldout']['depth_l1_cm']:.2f} cm", file=sys.stderr)
if run["tracked"] < run["frames"]:
    # small's 320x240 orbit turns 6 degrees a frame: ORB-SLAM3 loses it now and then, on any machine
    print(f"docker_smoke.sh: warning: ORB-SLAM3 lost track: {run['frames'] - run['tracked']} frames untracked",
          file=sys.stderr)
PY
say "ok: build $((t1 - t0)) s, run $((t3 - t2)) s, image $((size / 1000000)) MB, run folder $folder"
[ "$keep" = 1 ] || $engine rmi "$image" >/dev/null 2>&1 || true
