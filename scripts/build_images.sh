#!/usr/bin/env bash
# Build docker/Dockerfile for real with podman (no Docker daemon needed), on a base image made here from
# Debian's packages, and run the image's smoke stage (its RUN steps run dynamem inside the build).
#
#   bash scripts/build_images.sh            # base (debootstrap, cached) + runtime image + smoke stage
#   EXTRAS=sim bash scripts/build_images.sh # extras installed in the image (default: sim,ray; torch needs the
#                                           # CPU wheel index, not reachable from every machine)
#
# Not part of the test suite (minutes, and it needs root for debootstrap). Where no registry is reachable,
# python:3.11-slim cannot be pulled, so the base is `debootstrap --variant=minbase bookworm` (+ python3,
# python3-venv, ca-certificates), imported as localhost/dynamem-base:bookworm and passed as BASE_IMAGE.
# `podman build --isolation chroot` runs the RUN steps without a container runtime; `podman run` is not used
# (sandboxes that refuse it still build). Images: localhost/dynamem:latest (runtime), localhost/dynamem:smoke.
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS=${EXTRAS:-sim,ray}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
ROOTFS=${ROOTFS:-/var/tmp/dynamem-rootfs}
BASE=localhost/dynamem-base:bookworm
NICE=${NICE:-nice -n 15}
t0=$(date +%s)
say() { echo "[build_images $(($(date +%s) - t0)) s] $*"; }

if [ "$(id -u)" != 0 ]; then echo "build_images: needs root (debootstrap, podman's chroot isolation)" >&2; exit 2; fi
if ! command -v podman >/dev/null || ! command -v debootstrap >/dev/null; then
  say "installing podman and debootstrap (apt)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman debootstrap >/dev/null
fi

if ! podman image exists "$BASE"; then
  say "debootstrap --variant=minbase bookworm -> $ROOTFS"
  rm -rf "$ROOTFS"
  $NICE debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$ROOTFS" "$MIRROR" \
    > /tmp/dynamem-debootstrap.log 2>&1 || { tail -20 /tmp/dynamem-debootstrap.log >&2; exit 1; }
  rm -rf "$ROOTFS"/var/cache/apt/archives/*.deb "$ROOTFS"/var/lib/apt/lists/*
  say "podman import -> $BASE ($(du -sh "$ROOTFS" | cut -f1))"
  tar -C "$ROOTFS" -c . | podman import -q --change 'CMD ["/bin/bash"]' - "$BASE" >/dev/null
  rm -rf "$ROOTFS"
else
  say "base $BASE exists (podman rmi $BASE to rebuild it)"
fi

common=(--isolation chroot --network host -f docker/Dockerfile --build-arg "BASE_IMAGE=$BASE"
        --build-arg "EXTRAS=$EXTRAS")
# pip inside the build trusts what pip here trusts (a TLS-inspecting proxy's CA, where there is one): the host's
# bundle is mounted for the RUN steps only, not copied into the image
CA=${PIP_CERT:-/etc/ssl/certs/ca-certificates.crt}
if [ -f "$CA" ]; then common+=(-v "$CA:/run/dynamem-ca.crt:ro" --build-arg EXTRA_CA_CERT=/run/dynamem-ca.crt); fi
say "podman build --target runtime (EXTRAS=$EXTRAS)"
$NICE podman build "${common[@]}" --target runtime -t localhost/dynamem:latest . > /tmp/dynamem-build-runtime.log 2>&1 \
  || { tail -30 /tmp/dynamem-build-runtime.log >&2; exit 1; }
say "podman build --target smoke (dynamem --help, import, serve builtin + client round trip, eval, eval --ray)"
$NICE podman build "${common[@]}" --target smoke -t localhost/dynamem:smoke . > /tmp/dynamem-build-smoke.log 2>&1 \
  || { tail -30 /tmp/dynamem-build-smoke.log >&2; exit 1; }
grep '^smoke:' /tmp/dynamem-build-smoke.log
podman images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep dynamem
say "done (logs: /tmp/dynamem-build-runtime.log, /tmp/dynamem-build-smoke.log)"
