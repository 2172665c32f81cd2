#!/usr/bin/env bash
# Build the image with podman (see shared/notes/containers.md), run it on 127.0.0.1, check /readyz and
# one forecast, check it runs as non-root and stops cleanly on SIGTERM, then clean up.
#
#   scripts/docker_smoke.sh    # env: PORT (18080), IMAGE (localhost/reachcast:smoke), PYTHON,
#                              #      CHECKPOINT (a checkpoint directory to mount instead of the shipped one)
set -euo pipefail
cd "$(dirname "$0")/.."
PORT=${PORT:-18080}
IMAGE=${IMAGE:-localhost/reachcast:smoke}
BASE=localhost/debian-bookworm-minbase:latest
PYTHON=${PYTHON:-$(command -v python3)}
WORK=$(mktemp -d)
NAME="reachcast-smoke-$$"

cleanup() {
  podman rm -f "$NAME" >/dev/null 2>&1 || true
  rm -rf "$WORK" .whl/torch-*.whl
}
trap cleanup EXIT
log() { printf '[smoke %s] %s\n' "$(date +%T)" "$*" >&2; }  # stderr: log works inside $(...)

install_podman() {
  command -v podman >/dev/null && return
  log "installing podman"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman buildah debootstrap fuse-overlayfs uidmap \
    slirp4netns runc >/dev/null
}

configure_podman() {
  # This sandbox cannot raise rlimits, and crun fails on its hybrid cgroups: use runc with cgroupfs.
  local conf=/etc/containers/containers.conf
  grep -q default_ulimits "$conf" 2>/dev/null && return
  mkdir -p /etc/containers
  cat >"$conf" <<'CONF'
[containers]
default_ulimits = ["nofile=20000:20000", "nproc=4096:4096"]
[engine]
runtime = "runc"
cgroup_manager = "cgroupfs"
CONF
}

base_image() {
  podman image exists "$BASE" && return
  log "building the local Debian base (debootstrap)"
  debootstrap --variant=minbase bookworm "$WORK/rootfs" http://deb.debian.org/debian >/dev/null
  tar -C "$WORK/rootfs" -c . | podman import - "$BASE" >/dev/null
}

torch_wheel() {
  # The CPU wheel lies on this machine's disk; pip download finds it there without the network.
  mkdir -p .whl
  "$PYTHON" -m pip download -q torch==2.13.0 --no-deps -d "$WORK/wheels"
  ln -f "$WORK"/wheels/torch-*.whl .whl/ 2>/dev/null || cp "$WORK"/wheels/torch-*.whl .whl/
}

checkpoint_args() {
  # $CHECKPOINT if set; else the shipped checkpoint if there is one; else a tiny one built here.
  local dir=${CHECKPOINT:-}
  if [[ -z "$dir" ]]; then
    [[ -f model/weights/default/manifest.json ]] && return
    log "no shipped checkpoint: building the tiny one"
    dir=$WORK/ckpt
    "$PYTHON" -c "import sys; from model.train import build_tiny_checkpoint as b; b(sys.argv[1])" "$dir" >/dev/null
  fi
  cp -r "$dir" "$WORK/mounted" && chmod -R a+rX "$WORK/mounted"  # readable by the non-root user
  echo "-v $WORK/mounted:/ckpt:ro -e REACHCAST_CHECKPOINT=/ckpt"
}

wait_ready() {
  for _ in $(seq 1 120); do
    curl -sf "http://127.0.0.1:$PORT/readyz" >/dev/null && return 0
    sleep 1
  done
  podman logs "$NAME" | tail -40
  return 1
}

main() {
  install_podman
  configure_podman
  base_image
  torch_wheel
  log "building $IMAGE"
  local t0=$SECONDS
  podman build -q --format docker --build-arg BASE_IMAGE="$BASE" \
    --secret id=pipca,src=/etc/ssl/certs/ca-certificates.crt -t "$IMAGE" . >/dev/null
  log "built in $((SECONDS - t0)) s; size $(podman image inspect "$IMAGE" --format '{{.Size}}') bytes"
  # shellcheck disable=SC2046 # the checkpoint options are meant to split
  podman run -d --init --name "$NAME" -p "127.0.0.1:$PORT:8000" $(checkpoint_args) "$IMAGE" >/dev/null
  wait_ready
  log "ready: $(curl -s "http://127.0.0.1:$PORT/readyz")"
  local uid
  uid=$(podman exec "$NAME" id -u)
  [[ "$uid" != 0 ]] || { log "FAIL: the service runs as root"; return 1; }
  local body='{"agents":[{"id":"a","history":[[0,0],[0.4,0],[0.8,0.1],[1.2,0.1]]}],"num_samples":2,"seed":1}'
  local answer
  answer=$(curl -sf -H 'content-type: application/json' -d "$body" "http://127.0.0.1:$PORT/v1/forecast")
  "$PYTHON" -c "import json,sys; d=json.loads(sys.argv[1]); assert len(d['forecasts'][0]['trajectories']) == 2" \
    "$answer"
  log "forecast ok (uid $uid): ${answer:0:120}..."
  t0=$SECONDS
  podman stop -t 20 "$NAME" >/dev/null
  local code
  code=$(podman inspect "$NAME" --format '{{.State.ExitCode}}')
  log "stopped in $((SECONDS - t0)) s with exit code $code"
  [[ $((SECONDS - t0)) -lt 10 ]] || { log "FAIL: SIGTERM did not stop it promptly"; return 1; }
  log "PASS"
}

main "$@"
