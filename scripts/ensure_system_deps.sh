#!/bin/sh
# Installs the one system library open3d needs (libusb-1.0) when it is missing (Debian/Ubuntu).
set -e
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if command -v apt-get >/dev/null 2>&1; then
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    echo "installing libusb-1.0-0 (needed by open3d)" >&2
    $SUDO apt-get update -qq >/dev/null 2>&1 || true
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    echo "warning: libusb-1.0 not found and apt-get unavailable; install libusb-1.0 for open3d" >&2
fi
