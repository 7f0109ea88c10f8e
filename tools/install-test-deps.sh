#!/usr/bin/env bash
# What the test suite needs beyond `pip install -c constraints.txt -e ".[dev,cluster]"`:
# - LeRobot, for the export test that loads an export with LeRobotDataset and builds ACT's and
#   Diffusion's feature configurations (tests/export/test_lerobot.py), into the project's venv;
# - Debian's chromium, which the HTML report test drives headless (as root only).
# Idempotent: installs only what is missing. Run from anywhere; PYTHON picks the interpreter.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-.venv/bin/python}
[ -x "$PYTHON" ] || PYTHON=python3
lerobot=$(grep -i '^lerobot==' constraints.txt | cut -d= -f3)
if [ "$("$PYTHON" -m pip show lerobot 2>/dev/null | sed -n 's/^Version: //p')" = "$lerobot" ]; then
  echo "lerobot $lerobot already installed"
else
  # lerobot declares torch < 2.11 (this project pins 2.13): it goes in with --no-deps, after the
  # pure-Python modules its dataset and policy-configuration code imports (pinned in
  # constraints.txt). torchvision is left out: its wheel links CUDA's libtorch and does not load
  # beside the CPU torch; tests/helpers/lerobot.py stands in for its import.
  "$PYTHON" -m pip install -q -c constraints.txt accelerate av deepdiff diffusers draccus einops pyserial safetensors
  "$PYTHON" -m pip install -q -c constraints.txt --no-deps "lerobot==$lerobot"
  echo "lerobot $lerobot installed (--no-deps)"
fi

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
