#!/usr/bin/env bash
# Imports a Debian bookworm base image (localhost/terrainmesh-base:bookworm) into the local
# podman store from a debootstrap root file system: nothing comes from a container
# registry, only Debian's packages. Skips the work if the image exists.
#   deploy/base-image.sh [ROOTFS_DIR] [MIRROR]
# MIRROR (or DEBIAN_MIRROR) is the Debian archive to bootstrap from; by default the first
# Debian archive of this machine's own apt sources (deb822 `.sources` files or
# sources.list lines for bookworm), so a machine behind its own mirror uses it.
set -euo pipefail
export CONTAINERS_CONF="${CONTAINERS_CONF:-$(cd "$(dirname "$0")" && pwd)/podman/containers.conf}"
image=localhost/terrainmesh-base:bookworm
if podman image exists "$image"; then
  echo "$image exists"
  exit 0
fi
rootfs="${1:-$(mktemp -d)/rootfs}"
apt_mirror() {
  local f
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    # A stanza with suite bookworm: its first URI.
    awk 'BEGIN { RS = ""; FS = "\n" }
         /(^|\n)Suites:[^\n]*bookworm([ \n]|$)/ {
           for (i = 1; i <= NF; i++) if ($i ~ /^URIs:/) { split($i, u, " "); print u[2]; exit } }' "$f"
  done
  if [ -f /etc/apt/sources.list ]; then
    awk '$1 == "deb" && $0 ~ / bookworm / { for (i = 2; i <= NF; i++) if ($i ~ /^https?:/) { print $i; exit } }' \
      /etc/apt/sources.list
  fi
}
mirror="${2:-${DEBIAN_MIRROR:-$(apt_mirror | head -n 1)}}"
mirror="${mirror:-http://deb.debian.org/debian}"
if [ ! -x "$rootfs/bin/sh" ]; then
  echo "bootstrapping Debian bookworm from $mirror"
  debootstrap --variant=minbase bookworm "$rootfs" "$mirror"
fi
tar -C "$rootfs" -c . | podman import - "$image"
echo "imported $image"
