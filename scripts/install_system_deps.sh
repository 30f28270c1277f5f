#!/usr/bin/env bash
# System packages the simulators need on a headless CPU machine (README: "Tested versions"):
#  - a Vulkan driver SAPIEN accepts (ManiSkill3 on CPU): Mesa >= 25 lavapipe, from bookworm-backports on Debian 12;
#  - EGL + Mesa DRI for MuJoCo offscreen rendering (gymnasium-robotics images and videos);
#  - FFmpeg shared libraries, which torchcodec (LeRobot's video decoder) loads at import.
# Idempotent and quick when everything is present (`make install` runs it first).
#
# What happens where:
#  - not Debian-based (macOS, Fedora, ...): a note, exit 0: install a Vulkan driver (Mesa >= 25 lavapipe, or
#    your GPU's) and EGL yourself; the Python packages install as usual.
#  - Debian-based (Debian, Ubuntu), everything present: one line, exit 0.
#  - Debian-based, something missing, not root: exit 1 with the command to run (sudo this script once).
#  - Debian-based, root: apt-get install (on Debian 12 from bookworm-backports, added on the Debian mirror
#    already in use), then checks the result: exit 1 with what to do when Mesa is still < 25 or a package is
#    missing (e.g. a release without Mesa 25 such as Ubuntu 24.04).
#  - DMPO_SKIP_SYSTEM_DEPS=1: a note, exit 0, nothing checked or installed (a machine with a GPU Vulkan driver,
#    or that never runs ManiSkill on CPU).
#
# Options (for checks and tests; they never run apt-get):
#   --print-mirror   print the Debian mirror bookworm-backports would be added on, and exit (1: none found)
#   DRY_RUN=1        as root: say which source it would write and which apt-get commands it would run; writes nothing
# Environment: APT_ETC (default /etc/apt): the apt configuration directory read and written.
set -euo pipefail

PKGS="mesa-vulkan-drivers libvulkan1 libegl1 libegl-mesa0 libgl1-mesa-dri ffmpeg"
APT_ETC="${APT_ETC:-/etc/apt}"
OURS="dmpo-backports.sources"
DEBIAN_KEYRING=/usr/share/keyrings/debian-archive-keyring.gpg
say() { echo "[system-deps] $*"; }
die() { echo "[system-deps] error: $*" >&2; exit 1; }

mesa_major() {
  dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/' || true
}
# what is missing, as one phrase ("" when nothing is)
missing() {
  local m p out=()
  for p in $PKGS; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || out+=("$p")
  done
  m=$(mesa_major)
  if [ -n "$m" ] && [ "$m" -lt 25 ] 2>/dev/null; then out+=("Mesa >= 25 (installed: Mesa $m)"); fi
  echo "${out[*]:-}"
}

# Enabled `deb` sources serving `$1 main` that are Debian's: no Signed-By, or Debian's archive keyring (a
# third-party repository for Debian, e.g. a docker one, is signed with its vendor's key), and not the security
# archive. Prints the first URI of each, deb822 files (sources.list.d/*.sources, in name order) first, then the
# one-line format (sources.list, sources.list.d/*.list). Never fails (an empty output is "none").
debian_sources() {
  local suite=$1 f
  for f in "$APT_ETC"/sources.list.d/*.sources; do
    [ -f "$f" ] && [ "${f##*/}" != "$OURS" ] || continue
    awk -v suite="$suite" '
      function flush() {
        if (index(" " types " ", " deb ") && tolower(enabled) != "no" && index(" " suites " ", " " suite " ") \
            && index(" " comps " ", " main ") && (signed == "" || signed ~ /debian-archive-keyring/) \
            && uri != "" && uri !~ /security/) print uri
        types = suites = comps = signed = uri = enabled = key = ""
      }
      /^[ \t]*#/ { next }
      /^[ \t]*$/ { flush(); next }
      /^[ \t]/ { if (key == "signed-by") signed = signed " (inline key)"; next }  # continuation line
      {
        i = index($0, ":"); if (i == 0) next
        key = tolower(substr($0, 1, i - 1)); val = substr($0, i + 1)
        gsub(/[ \t]+/, " ", val); sub(/^ /, "", val); sub(/ $/, "", val)
        if (key == "types") types = val
        else if (key == "uris") { split(val, u, " "); uri = u[1] }
        else if (key == "suites") suites = val
        else if (key == "components") comps = val
        else if (key == "signed-by") signed = val
        else if (key == "enabled") enabled = val
      }
      END { flush() }' "$f" || true
  done
  for f in "$APT_ETC/sources.list" "$APT_ETC"/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    awk -v suite="$suite" '
      { sub(/#.*/, "") }
      $1 != "deb" { next }
      {
        i = 2; signed = ""
        if (substr($2, 1, 1) == "[") {  # [option=value ...], possibly with spaces inside the brackets
          for (; i <= NF; i++) {
            o = $i; gsub(/\[/, "", o); gsub(/\]/, "", o)
            if (o ~ /^signed-by=/) signed = substr(o, 11)
            if ($i ~ /\]$/) { i++; break }
          }
        }
        uri = $i; s = $(i + 1); comps = " "
        for (j = i + 2; j <= NF; j++) comps = comps $j " "
        if (s == suite && index(comps, " main ") && (signed == "" || signed ~ /debian-archive-keyring/) \
            && uri != "" && uri !~ /security/) print uri
      }' "$f" || true
  done
}

debian_mirror() {  # the first Debian mirror for bookworm, or a one-line error
  local all
  all=$(debian_sources bookworm)
  [ -n "$all" ] || die "no Debian mirror for bookworm in $APT_ETC/sources.list or $APT_ETC/sources.list.d/ (an enabled 'deb' source with suite bookworm, component main, signed by Debian's archive keyring): add one, or add bookworm-backports yourself and rerun"
  echo "${all%%$'\n'*}"
}

if [ "${1:-}" = "--print-mirror" ]; then
  debian_mirror
  exit 0
elif [ -n "${1:-}" ]; then
  die "unknown option $1 (only --print-mirror)"
fi

if [ "${DMPO_SKIP_SYSTEM_DEPS:-0}" = 1 ]; then
  say "skipped (DMPO_SKIP_SYSTEM_DEPS=1): ManiSkill on CPU needs a Vulkan driver (Mesa >= 25 lavapipe), MuJoCo EGL, LeRobot FFmpeg" >&2
  exit 0
fi
if ! command -v dpkg-query >/dev/null 2>&1 || [ ! -f /etc/debian_version ]; then
  say "not a Debian system: install a Vulkan driver (Mesa >= 25 lavapipe) and EGL yourself" >&2
  exit 0
fi
need=$(missing)
if [ -z "$need" ]; then
  say "Vulkan (Mesa $(mesa_major)), EGL and FFmpeg present"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  die "not root and missing: $need; run 'sudo $0' once (or set DMPO_SKIP_SYSTEM_DEPS=1 to go on without them: ManiSkill on CPU then fails at import)"
fi

export DEBIAN_FRONTEND=noninteractive
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
target=()
if [ "$codename" = "bookworm" ]; then
  # Mesa 22 (bookworm) lavapipe is rejected by SAPIEN; add bookworm-backports on the Debian mirror in use.
  # Our own file is rewritten when it points elsewhere (an earlier version could pick a third-party mirror).
  if [ -z "$(debian_sources bookworm-backports)" ]; then
    uri=$(debian_mirror)
    want=$(printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: %s\n' \
      "$uri" "$DEBIAN_KEYRING")
    if [ "$(cat "$APT_ETC/sources.list.d/$OURS" 2>/dev/null || true)" != "$want" ]; then
      if [ "${DRY_RUN:-0}" = 1 ]; then
        say "DRY_RUN: would write bookworm-backports on $uri to $APT_ETC/sources.list.d/$OURS"
      else
        echo "$want" > "$APT_ETC/sources.list.d/$OURS"
        say "added bookworm-backports on $uri ($APT_ETC/sources.list.d/$OURS)"
      fi
    fi
  fi
  target=(-t bookworm-backports)
fi
if [ "${DRY_RUN:-0}" = 1 ]; then
  say "DRY_RUN: would run apt-get update; apt-get install -y ${target[*]} $PKGS"
  exit 0
fi
fix="see the apt errors above; the bookworm-backports source is $APT_ETC/sources.list.d/$OURS"
apt-get update -qq || die "apt-get update failed: $fix"
# shellcheck disable=SC2086
apt-get install -y -qq "${target[@]}" $PKGS >/dev/null || die "apt-get install failed: $fix"
need=$(missing)
if [ -n "$need" ]; then
  if [ "$codename" = "bookworm" ]; then
    die "after apt-get install still missing: $need; check that bookworm-backports is used ('apt-cache policy mesa-vulkan-drivers' should list a 25.x candidate from $APT_ETC/sources.list.d/$OURS)"
  fi
  die "after apt-get install still missing: $need; ${codename:-this release} has no Mesa >= 25 (SAPIEN rejects older lavapipe): use Debian 12 or a release with Mesa 25, or set DMPO_SKIP_SYSTEM_DEPS=1 on a machine with a GPU Vulkan driver"
fi
say "installed Vulkan (Mesa $(mesa_major)), EGL and FFmpeg"
