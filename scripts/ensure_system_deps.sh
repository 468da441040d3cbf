#!/bin/sh
# System packages (Debian/Ubuntu), installed only when missing:
#   libusb-1.0-0  required by open3d: every set-up (`make setup`, `make demo`, `make test`)
#   chromium      the test set-up only (`--test`, from `make test` / `make test-fast`): the report test
#                 renders the HTML page in headless Chromium and skips with its reason without it.
#                 `make demo` never installs a web browser.
# Usage: sh scripts/ensure_system_deps.sh [--test]
set -e
SUDO=""
[ "$(id -u)" -eq 0 ] || SUDO="sudo"
updated=""
apt_install() {
    command -v apt-get >/dev/null 2>&1 || return 1
    if [ -z "$updated" ]; then
        $SUDO apt-get update -qq >/dev/null 2>&1 || true
        updated=1
    fi
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$@" >/dev/null 2>&1
}
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "installing libusb-1.0-0 (needed by open3d)" >&2
    apt_install libusb-1.0-0 || { echo "error: install libusb-1.0 (Debian: libusb-1.0-0) for open3d" >&2; exit 1; }
fi
if [ "${1:-}" = "--test" ] && [ "${DEEPMVS_SKIP_CHROMIUM:-0}" != "1" ] && ! command -v chromium >/dev/null 2>&1; then
    echo "test set-up: installing chromium, a web browser, only for the HTML report rendering test" \
        "(skipped without it; DEEPMVS_SKIP_CHROMIUM=1 skips this; make demo never installs it)" >&2
    apt_install chromium || echo "warning: chromium not installed; the report rendering test will be skipped" >&2
fi
exit 0
