#!/usr/bin/env bash
# Debian packages the Python dependencies need at run time: Open3D's import loads libusb-1.0.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
    echo "installing libusb-1.0-0 (needed by Open3D)"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    echo "Open3D needs libusb-1.0; install it first:  sudo apt-get install libusb-1.0-0" >&2
    exit 1
fi
