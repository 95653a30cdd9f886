#!/usr/bin/env bash
# Install a Vulkan driver that SAPIEN (ManiSkill3) accepts on a CPU-only Debian 12 machine:
# Mesa >= 25 lavapipe from bookworm-backports (Debian 12's own Mesa 22.3 lavapipe is rejected).
#
# The backports source is derived from the machine's existing Debian apt source (same mirror and
# keyring, suite bookworm-backports); no host name is written here. Idempotent: does nothing when
# a lavapipe ICD from Mesa >= 25 is already installed. Exits non-zero with a message saying why
# when it cannot install (not Debian 12, no Debian source, not root and no sudo).
#
#   scripts/install_vulkan.sh                 install (root or password-less sudo)
#   scripts/install_vulkan.sh --print-source  only print the derived apt source (APT_ETC=/etc/apt)
set -euo pipefail
APT_ETC=${APT_ETC:-/etc/apt}
PRINT_ONLY=0
[ "${1:-}" = "--print-source" ] && PRINT_ONLY=1

derive_source() {
  # Find the mirror and keyring of the main Debian source (deb822 .sources first, then one-line lists).
  uri=""; keyring=""
  for f in "$APT_ETC"/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    block_uri=""; block_suites=""; block_key=""
    while IFS= read -r line || [ -n "$line" ]; do
      case "$line" in
        URIs:*) block_uri="${line#URIs:}";;
        Suites:*) block_suites="${line#Suites:}";;
        Signed-By:*) block_key="${line#Signed-By:}";;
        "") if [ -z "$uri" ] && echo " $block_suites " | grep -qE '[[:space:]]bookworm[[:space:]]'; then
              uri="$block_uri"; keyring="$block_key"; fi
            block_uri=""; block_suites=""; block_key="";;
      esac
    done < "$f"
    if [ -z "$uri" ] && echo " $block_suites " | grep -qE '[[:space:]]bookworm[[:space:]]'; then
      uri="$block_uri"; keyring="$block_key"
    fi
  done
  if [ -z "$uri" ] && [ -f "$APT_ETC/sources.list" ]; then
    uri=$(awk '$1 == "deb" && $0 ~ / bookworm / {for (i = 2; i <= NF; i++) if ($i ~ /^(https?|file|mirror):/) {print $i; exit}}' "$APT_ETC/sources.list")
  fi
  uri=$(echo "$uri" | awk '{print $1}')
  keyring=$(echo "$keyring" | awk '{print $1}')
  case "$keyring" in /*) ;; *) keyring="";; esac  # an inline key block is not carried over
  if [ -z "$uri" ]; then
    echo "install_vulkan: no Debian 'bookworm' apt source found in $APT_ETC to derive bookworm-backports from" >&2
    exit 4
  fi
  printf "Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\n" "$uri"
  [ -n "$keyring" ] && printf "Signed-By: %s\n" "$keyring"
  return 0
}

if [ "$PRINT_ONLY" -eq 1 ]; then derive_source; exit $?; fi

ICD_GLOB=/usr/share/vulkan/icd.d/lvp_icd*.json
mesa_major() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | sed -E 's/^([0-9]+:)?([0-9]+).*/\2/'; }

if compgen -G "$ICD_GLOB" >/dev/null && [ "$(mesa_major || echo 0)" -ge 25 ] 2>/dev/null; then
  echo "install_vulkan: Mesa $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) lavapipe already installed"
  exit 0
fi

. /etc/os-release 2>/dev/null || true
if [ "${ID:-}" != "debian" ] || [ "${VERSION_CODENAME:-}" != "bookworm" ]; then
  echo "install_vulkan: this script knows Debian 12 (bookworm) only; found ${PRETTY_NAME:-unknown}." >&2
  echo "  Install a Vulkan driver with Mesa >= 25 lavapipe (or a GPU driver) by hand for ManiSkill." >&2
  exit 2
fi

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null && sudo -n true 2>/dev/null; then SUDO="sudo -n"; else
    echo "install_vulkan: needs root (or password-less sudo) to add an apt source and install mesa-vulkan-drivers" >&2
    exit 3
  fi
fi

target=/etc/apt/sources.list.d/torchrl-crit-bookworm-backports.sources
tmp=$(mktemp)
derive_source > "$tmp" || { rm -f "$tmp"; exit 4; }
uri=$(awk '/^URIs:/ {print $2}' "$tmp")
$SUDO install -m 0644 "$tmp" "$target"
rm -f "$tmp"
echo "install_vulkan: added $target (URIs: $uri, suite bookworm-backports)"
$SUDO apt-get update -qq -o Dir::Etc::sourcelist="$target" -o Dir::Etc::sourceparts=- -o APT::Get::List-Cleanup=0
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
if ! compgen -G "$ICD_GLOB" >/dev/null || [ "$(mesa_major || echo 0)" -lt 25 ]; then
  echo "install_vulkan: mesa-vulkan-drivers from bookworm-backports did not give Mesa >= 25 lavapipe" >&2
  exit 5
fi
echo "install_vulkan: Mesa $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) lavapipe installed"
