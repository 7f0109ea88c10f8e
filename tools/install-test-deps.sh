#!/usr/bin/env bash
# System packages the test suite needs beyond the Python ones: Debian's chromium, which the
# HTML report test drives headless. Idempotent: installs only what is missing. Run as root.
set -euo pipefail

if command -v chromium >/dev/null 2>&1; then
  echo "chromium already installed"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "not root: skipping the chromium install (the HTML report test will skip)"
  exit 0
fi
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq chromium  # with its recommended fonts, so screenshots show text
echo "chromium installed at $(command -v chromium)"
