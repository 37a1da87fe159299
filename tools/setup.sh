#!/usr/bin/env bash
# Install everything beamcal needs on a Debian machine, idempotently:
# Debian packages through apt-get, Python packages into .venv/ at the repository root.
set -euo pipefail
cd "$(dirname "$0")/.."

DEBIAN_PACKAGES=(build-essential cmake ninja-build clang lld llvm libclang-rt-14-dev
                 libpcap-dev libcmocka-dev libeigen3-dev python3-venv python3-dev pkg-config iproute2
                 crossbuild-essential-arm64 crossbuild-essential-s390x qemu-user
                 lintian    # lintian: make test-package checks the .deb with it
                 libsimde-dev)  # SIMD Everywhere (headers): the emulated AVX-512 kernel test
# make test-cross downloads the targets' cmocka packages (apt-get download libcmocka0:arm64 ...):
# apt must know those architectures
CROSS_ARCHITECTURES=(arm64 s390x)

SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
added_arch=0
for a in "${CROSS_ARCHITECTURES[@]}"; do
  if ! dpkg --print-foreign-architectures | grep -qx "$a"; then
    echo "setup: dpkg --add-architecture $a"
    $SUDO dpkg --add-architecture "$a"
    added_arch=1
  fi
done
((added_arch)) && $SUDO apt-get update -qq
missing=()
for p in "${DEBIAN_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  echo "setup: apt-get install ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PYTHON=${PYTHON:-python3}
stamp=.venv/.requirements.sha256
want=$(cat requirements.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ ! -x .venv/bin/python ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup: python virtual environment .venv (requirements.txt, beamcal editable from pyproject.toml)"
  [ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip >/dev/null
  .venv/bin/python -m pip install -q -r requirements.txt
  .venv/bin/python -m pip install -q --no-deps -e .
  echo "$want" > "$stamp"
fi
