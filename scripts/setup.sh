#!/usr/bin/env bash
# Installs esm's build dependencies from Debian's packages when missing,
# and any further packages named as arguments (scripts/cross_arm64.sh:
# the AArch64 cross compiler and qemu).
# Idempotent: does nothing when everything is present.
set -euo pipefail
pkgs=(cmake g++ make libeigen3-dev libxsimd-dev doctest-dev libstb-dev "$@")
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  SUDO=""
  if [ "$(id -u)" != 0 ]; then SUDO=sudo; fi
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
