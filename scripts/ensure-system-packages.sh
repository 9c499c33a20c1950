#!/usr/bin/env bash
# Debian packages the project needs besides its Python dependencies:
#   libusb-1.0-0  Open3D's import loads libusb-1.0;
#   colmap        COLMAP 3.8's command line, the real client the tests check exported and
#                 merged models against (model_analyzer);
#   chromium      a real browser the report's test renders the HTML report in (headless).
set -euo pipefail
missing=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
command -v colmap >/dev/null || missing+=(colmap)
command -v chromium >/dev/null || missing+=(chromium)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
    echo "installing ${missing[*]} from Debian"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
    echo "missing Debian packages; install them first:  sudo apt-get install ${missing[*]}" >&2
    exit 1
fi
