#!/usr/bin/env bash
# make package: dist/beamcal_<version>_<arch>.deb with dpkg-deb (no debhelper needed).
#   packaging/build-deb.sh [--build DIR] [--version V] [--out DIR]
# --build: a build directory with bin/ (default: a portable clang Release build in build-pkg:
#          every kernel path built in and chosen at run time, no -march=native).
# --version: default BC_VERSION_STRING of firmware/include/beamcal/bc_version.h.
set -euo pipefail
cd "$(dirname "$0")/.."
build="" version="" out=dist
while [ $# -gt 0 ]; do
  case "$1" in
    --build) build=$2; shift 2 ;;
    --version) version=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    *) echo "build-deb.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
if [ -z "$build" ]; then
  build=build-pkg
  cmake -S . -B "$build" -G Ninja -Wno-dev -DCMAKE_C_COMPILER=clang -DCMAKE_CXX_COMPILER=clang++ \
        -DCMAKE_BUILD_TYPE=Release -DBEAMCAL_NATIVE=OFF >/dev/null
  cmake --build "$build" -j "${JOBS:-2}" --target beamcald beamcal-correct beamcal-replay beamcal-bench beamcal-can-dump
fi
[ -n "$version" ] || version=$(sed -n 's/^#define BC_VERSION_STRING "\(.*\)"/\1/p' firmware/include/beamcal/bc_version.h)
arch=$(dpkg --print-architecture)
apps=(beamcald beamcal-correct beamcal-replay beamcal-bench beamcal-can-dump)
for a in "${apps[@]}"; do
  [ -x "$build/bin/$a" ] || { echo "build-deb.sh: $build/bin/$a missing" >&2; exit 1; }
done
if grep -q '^BEAMCAL_NATIVE:BOOL=ON' "$build/CMakeCache.txt" 2>/dev/null; then
  echo "build-deb.sh: $build is a -march=native build; a package must be portable" >&2; exit 1
fi

stage=$(mktemp -d)
trap 'rm -rf "$stage"' EXIT
root="$stage/root"
install -d "$root/DEBIAN" "$root/usr/bin" "$root/usr/share/man/man1" "$root/usr/share/doc/beamcal" \
           "$root/lib/systemd/system" "$root/etc/beamcal" "$root/var/lib/beamcal/tables" "$root/var/lib/beamcal/captures"
for a in "${apps[@]}"; do
  install -m 0755 "$build/bin/$a" "$root/usr/bin/$a"
  strip --strip-unneeded --remove-section=.comment --remove-section=.note "$root/usr/bin/$a"
  python3 packaging/help2man.py "$root/usr/bin/$a" "$version" | gzip -9n > "$root/usr/share/man/man1/$a.1.gz"
done
install -m 0644 packaging/systemd/beamcald@.service "$root/lib/systemd/system/beamcald@.service"
install -m 0644 packaging/etc/default.conf "$root/etc/beamcal/default.conf"
install -m 0644 packaging/debian/copyright "$root/usr/share/doc/beamcal/copyright"
install -m 0644 README.md "$root/usr/share/doc/beamcal/README.md"
install -m 0644 protocol/point-stream.md "$root/usr/share/doc/beamcal/point-stream.md"
install -m 0644 protocol/can-status.md "$root/usr/share/doc/beamcal/can-status.md"
install -m 0644 protocol/beamcal.dbc "$root/usr/share/doc/beamcal/beamcal.dbc"
gzip -9n "$root/usr/share/doc/beamcal/README.md" "$root/usr/share/doc/beamcal/point-stream.md" \
         "$root/usr/share/doc/beamcal/can-status.md"
{
  echo "beamcal ($version) unstable; urgency=medium"
  echo
  echo "  * beamcal $version: see the repository history."
  echo
  echo " -- beamcal maintainers <beamcal@example.org>  $(date -R -d @"${SOURCE_DATE_EPOCH:-$(git log -1 --format=%ct 2>/dev/null || date +%s)}")"
} | gzip -9n > "$root/usr/share/doc/beamcal/changelog.gz"
for s in postinst prerm postrm; do install -m 0755 "packaging/debian/$s" "$root/DEBIAN/$s"; done
echo /etc/beamcal/default.conf > "$root/DEBIAN/conffiles"

# run-time dependencies of the binaries, as dpkg-shlibdeps finds them
mkdir -p "$stage/src/debian"
printf 'Source: beamcal\n\nPackage: beamcal\nArchitecture: any\n' > "$stage/src/debian/control"
depends=$(cd "$stage/src" && dpkg-shlibdeps -O "${apps[@]/#/$root/usr/bin/}" 2>/dev/null | sed -n 's/^shlibs:Depends=//p')
size=$(du -sk --exclude=DEBIAN "$root" | cut -f1)
cat > "$root/DEBIAN/control" <<CONTROL
Package: beamcal
Version: $version
Architecture: $arch
Maintainer: beamcal maintainers <beamcal@example.org>
Installed-Size: $size
Depends: ${depends:-libc6}, passwd
Section: science
Priority: optional
Homepage: https://example.invalid/beamcal
Description: HDL-64E S2 lidar calibration: vehicle daemon and tools
 beamcald applies a beamcal calibration table to the live UDP packets of a
 Velodyne HDL-64E S2 and forwards the corrected points (one systemd instance
 per sensor, beamcald@NAME reading /etc/beamcal/NAME.conf), with a CAN status
 channel. Also beamcal-correct (pcap to CSV), beamcal-replay, beamcal-bench
 and beamcal-can-dump.
CONTROL
mkdir -p "$out"
deb="$out/beamcal_${version}_${arch}.deb"
dpkg-deb --root-owner-group -Zxz --build "$root" "$deb" >/dev/null
echo "$deb"
