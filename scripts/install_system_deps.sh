#!/usr/bin/env bash
# System packages the simulators need on a headless CPU machine (README: "Tested versions"):
#  - a Vulkan driver SAPIEN accepts (ManiSkill3 on CPU): Mesa >= 25 lavapipe, from bookworm-backports on Debian 12;
#  - EGL + Mesa DRI for MuJoCo offscreen rendering (gymnasium-robotics images and videos);
#  - FFmpeg shared libraries, which torchcodec (LeRobot's video decoder) loads at import.
# Idempotent and quick when everything is present. Does nothing (with a note) when not root or not Debian.
set -euo pipefail

PKGS="mesa-vulkan-drivers libvulkan1 libegl1 libegl-mesa0 libgl1-mesa-dri ffmpeg"
mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/'; }
have_all() {
  local m; m=$(mesa_major)
  [ -n "$m" ] && [ "$m" -ge 25 ] || return 1
  for p in $PKGS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || return 1
  done
}

if ! command -v dpkg-query >/dev/null 2>&1 || [ ! -f /etc/debian_version ]; then
  echo "[system-deps] not a Debian system: install a Vulkan driver (Mesa >= 25 lavapipe) and EGL yourself" >&2
  exit 0
fi
if have_all; then
  echo "[system-deps] Vulkan (Mesa $(mesa_major)), EGL and FFmpeg present"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "[system-deps] not root: run 'sudo $0' once (needs: $PKGS, Mesa >= 25)" >&2
  exit 0
fi

export DEBIAN_FRONTEND=noninteractive
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
target=()
if [ "$codename" = "bookworm" ]; then
  # Mesa 22 (bookworm) lavapipe is rejected by SAPIEN; add bookworm-backports on the mirror already in use.
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    uri=$(grep -rhs "^URIs:" /etc/apt/sources.list.d/*.sources | grep -v security | head -n1 | awk '{print $2}')
    [ -n "$uri" ] || uri=$(grep -hs "^deb " /etc/apt/sources.list | grep -v security | head -n1 | awk '{print $2}')
    [ -n "$uri" ] || { echo "[system-deps] cannot find the Debian mirror in apt sources" >&2; exit 1; }
    printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
      "$uri" > /etc/apt/sources.list.d/dmpo-backports.sources
    echo "[system-deps] added bookworm-backports"
  fi
  target=(-t bookworm-backports)
fi
apt-get update -qq
# shellcheck disable=SC2086
apt-get install -y -qq "${target[@]}" $PKGS >/dev/null
echo "[system-deps] installed Vulkan (Mesa $(mesa_major)), EGL and FFmpeg"
