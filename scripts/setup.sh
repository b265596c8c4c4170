#!/usr/bin/env bash
# Set up evmap on a fresh machine: system library for Open3D, a virtual environment in .venv,
# the CPU build of torch, and evmap itself (editable) with its test extras.
# Idempotent: a second run only checks. Prints what it cannot install and exits non-zero.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
VENV=.venv
TORCH_VERSION=2.13.0
say() { printf '[evmap setup] %s\n' "$*" >&2; }
fail() { say "ERROR: $*"; exit 1; }

# 1. libusb-1.0 (open3d-cpu links against it)
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing the Debian package libusb-1.0-0 (needed by open3d-cpu)"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0; } >/dev/null 2>&1 \
      || fail "could not install libusb-1.0-0 with apt-get; install it by hand (apt-get install -y libusb-1.0-0)"
  else
    fail "libusb-1.0 is missing and this shell cannot apt-get it (not root or no apt); run: sudo apt-get install -y libusb-1.0-0"
  fi
fi

# 2. virtual environment
if [ ! -x "$VENV/bin/python" ]; then
  say "creating $VENV with $($PY --version 2>&1)"
  "$PY" -m venv "$VENV" || fail "python -m venv failed (is the venv module installed?)"
fi
PIP="$VENV/bin/python -m pip"

# 3. torch, the CPU build (any other request pulls a multi-GB CUDA build)
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '$TORCH_VERSION')" 2>/dev/null; then
  say "installing torch==$TORCH_VERSION (CPU)"
  $PIP install -q "torch==$TORCH_VERSION" 2>&1 | grep -v '^WARNING: Location' >&2 \
    || true
  "$VENV/bin/python" -c "import torch" 2>/dev/null \
    || fail "could not install torch==$TORCH_VERSION; install the CPU wheel of torch $TORCH_VERSION into $VENV by hand"
fi

# 4. evmap itself, editable, with the test and distributed (Ray) extras (reinstalled when pyproject.toml changes)
stamp="$VENV/.evmap-installed"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || ! "$VENV/bin/python" -c "import evmap.mapping" 2>/dev/null; then
  say "installing evmap and its dependencies into $VENV"
  $PIP install -q -e ".[test,distributed]" 2>&1 | grep -v '^WARNING: Location' >&2 || true
  "$VENV/bin/python" -c "import evmap.mapping, torch" 2>/dev/null || fail "pip install -e '.[test,distributed]' failed (see above)"
  echo "$want" > "$stamp"
fi
"$VENV/bin/python" -c "import open3d" 2>/dev/null \
  || fail "open3d-cpu does not import; check that libusb-1.0-0 is installed and that pip could reach the package index"
say "ready: $VENV ($("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)'))"
