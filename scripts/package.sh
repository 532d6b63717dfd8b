#!/usr/bin/env bash
# The Debian package of the daemon: target/debian/propguard_<version>_<arch>.deb
#
#   scripts/package.sh                      # amd64: release build, the venv's ONNX Runtime
#   scripts/package.sh --arch arm64         # cross-built daemon, ONNX Runtime's aarch64 wheel
#   scripts/package.sh --binary FILE --out DIR   # package this daemon binary (tests)
#
# COMPRESSION (xz, default; gzip, zstd, none) is dpkg-deb's -Z.
# Holds: /usr/bin/propguard; ONNX Runtime (the pinned version of
# tests/python/requirements.txt) and its licence under /usr/lib/propguard
# and /usr/share/doc/propguard, where the daemon finds it without
# ORT_DYLIB_PATH; the models and airframes under /usr/share/propguard; the
# config as a conffile, /etc/propguard/propguard.toml; the systemd unit; a
# sysusers entry (the propguard user) and a tmpfiles one (/var/lib/propguard,
# /var/log/propguard). After `dpkg -i`: `systemctl enable --now propguard`.
#
# arm64 needs the Rust target and a cross linker:
#   rustup target add aarch64-unknown-linux-gnu
#   apt-get install gcc-aarch64-linux-gnu
# Without them the script says so and stops. Built with dpkg-deb: the
# package is a folder tree and six small files, no packaging tool needed.
set -euo pipefail
cd "$(dirname "$0")/.."

arch=amd64
binary=
out=target/debian
while [[ $# -gt 0 ]]; do
  case "$1" in
    --arch) arch=$2; shift 2 ;;
    --binary) binary=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    *) echo "usage: scripts/package.sh [--arch amd64|arm64] [--binary FILE] [--out DIR]" >&2; exit 2 ;;
  esac
done
case "$arch" in
  amd64) triple=x86_64-unknown-linux-gnu; wheel_platform=(manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64) ;;
  arm64) triple=aarch64-unknown-linux-gnu; wheel_platform=(manylinux_2_28_aarch64 manylinux_2_27_aarch64 manylinux_2_17_aarch64 manylinux2014_aarch64) ;;
  *) echo "--arch $arch: amd64 or arm64" >&2; exit 2 ;;
esac
command -v dpkg-deb >/dev/null || { echo "dpkg-deb is not installed (apt-get install dpkg)" >&2; exit 1; }

version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -n 1)
ort_version=$(sed -n 's/^onnxruntime==//p' tests/python/requirements.txt)
[[ -n "$version" && -n "$ort_version" ]] || { echo "no version in Cargo.toml or tests/python/requirements.txt" >&2; exit 1; }

# The daemon.
host=$(rustc -vV | sed -n 's/^host: //p')
if [[ -z "$binary" ]]; then
  if [[ "$triple" == "$host" ]]; then
    cargo build --release -p propguard --bin propguard >&2
    binary=target/release/propguard
  else
    if ! rustup target list --installed 2>/dev/null | grep -qx "$triple"; then
      echo "cannot build the $arch daemon: the Rust target $triple is not installed" >&2
      echo "  rustup target add $triple   (and a linker: apt-get install gcc-aarch64-linux-gnu)" >&2
      exit 1
    fi
    linker=aarch64-linux-gnu-gcc
    command -v "$linker" >/dev/null || { echo "cannot link the $arch daemon: $linker is not installed (apt-get install gcc-aarch64-linux-gnu)" >&2; exit 1; }
    CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=$linker \
      cargo build --release -p propguard --bin propguard --target "$triple" >&2
    binary=target/$triple/release/propguard
  fi
fi
[[ -x "$binary" ]] || { echo "$binary: no daemon binary" >&2; exit 1; }

# ONNX Runtime: the shared library of the pinned wheel for this architecture
# (for the host's own, the one the venv of scripts/python-env.sh installed).
wheels=target/ort-wheels/$arch
if [[ "$triple" == "$host" ]]; then
  py=$(scripts/python-env.sh --tests-only)
  wheels=$("$py" -c 'import onnxruntime, os; print(os.path.dirname(os.path.dirname(onnxruntime.__file__)))')
fi
lib=$(ls "$wheels"/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | head -n 1 || true)
if [[ -z "$lib" ]]; then
  py=$(scripts/python-env.sh --tests-only)
  mkdir -p "$wheels"
  platforms=()
  for p in "${wheel_platform[@]}"; do platforms+=(--platform "$p"); done
  "$py" -m pip download --quiet --no-deps --only-binary=:all: "${platforms[@]}" \
    --python-version 3.11 -d "$wheels" "onnxruntime==$ort_version" >&2
  whl=$(ls "$wheels"/onnxruntime-"$ort_version"-*.whl | head -n 1)
  "$py" -m zipfile -e "$whl" "$wheels" >&2
  lib=$(ls "$wheels"/onnxruntime/capi/libonnxruntime.so.* | head -n 1)
fi

root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
chmod 0755 "$root"
install -D -m 0755 "$binary" "$root/usr/bin/propguard"
# Line tables and debug info stay in target/; the package carries the code.
strip_tool=strip
[[ "$arch" == arm64 ]] && strip_tool=aarch64-linux-gnu-strip
if command -v "$strip_tool" >/dev/null; then "$strip_tool" --strip-debug "$root/usr/bin/propguard"; fi
install -D -m 0644 "$lib" "$root/usr/lib/propguard/$(basename "$lib")"
install -D -m 0644 "$wheels/onnxruntime/LICENSE" "$root/usr/share/doc/propguard/onnxruntime/LICENSE"
install -D -m 0644 "$wheels/onnxruntime/ThirdPartyNotices.txt" "$root/usr/share/doc/propguard/onnxruntime/ThirdPartyNotices.txt"
# The models with their cards (their plots stay in the repository).
find onnx airframes -type f \( -name '*.onnx' -o -name '*.md' -o -name '*.toml' \) | while read -r f; do
  install -D -m 0644 "$f" "$root/usr/share/propguard/$f"
done
install -D -m 0644 systemd/propguard.toml "$root/etc/propguard/propguard.toml"
install -D -m 0644 systemd/propguard.service "$root/lib/systemd/system/propguard.service"
install -D -m 0644 /dev/stdin "$root/usr/lib/sysusers.d/propguard.conf" <<'EOF'
u propguard - "PropGuard propeller-failure daemon" /var/lib/propguard
m propguard dialout
EOF
install -D -m 0644 /dev/stdin "$root/usr/lib/tmpfiles.d/propguard.conf" <<'EOF'
d /var/lib/propguard 0700 propguard propguard -
d /var/log/propguard 0700 propguard propguard -
EOF

mkdir -p "$root/DEBIAN"
cat > "$root/DEBIAN/control" <<EOF
Package: propguard
Version: $version
Architecture: $arch
Maintainer: PropGuard developers
Depends: libc6, libstdc++6, libgcc-s1, systemd
Section: misc
Priority: optional
Description: propeller-failure detection and recovery for quadrotors
 A companion-computer daemon: reads the flight controller's MAVLink
 telemetry, detects a lost propeller and flies the vehicle on three or two
 motors with learned recovery policies. ONNX Runtime $ort_version included.
EOF
echo /etc/propguard/propguard.toml > "$root/DEBIAN/conffiles"
cat > "$root/DEBIAN/postinst" <<'EOF'
#!/bin/sh
set -e
if [ "$1" = configure ]; then
  systemd-sysusers propguard.conf
  systemd-tmpfiles --create propguard.conf
  if [ -d /run/systemd/system ]; then systemctl daemon-reload; fi
fi
EOF
cat > "$root/DEBIAN/prerm" <<'EOF'
#!/bin/sh
set -e
if [ -d /run/systemd/system ] && [ "$1" = remove ]; then systemctl stop propguard || true; fi
EOF
cat > "$root/DEBIAN/postrm" <<'EOF'
#!/bin/sh
set -e
if [ -d /run/systemd/system ]; then systemctl daemon-reload || true; fi
EOF
chmod 0755 "$root/DEBIAN/postinst" "$root/DEBIAN/prerm" "$root/DEBIAN/postrm"

mkdir -p "$out"
deb="$out/propguard_${version}_${arch}.deb"
dpkg-deb --root-owner-group -Z"${COMPRESSION:-xz}" --build "$root" "$deb" >&2
echo "$deb"
