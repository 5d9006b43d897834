#!/usr/bin/env bash
# One-shot, idempotent set-up used by `make demo` and `make test`:
#   1. Debian runtime libraries (open3d: libusb-1.0-0, libgl1, libgomp1; MuJoCo off-screen: libegl1,
#      libosmesa6, libgl1-mesa-dri; a C++ compiler for fpsample's source build) - installed only when missing,
#      through sudo when not root;
#   2. .venv with Python 3.11 (or $T3DP_PYTHON, e.g. python3.12) when missing;
#   3. the project and its verified pins (constraints.txt) - skipped when neither changed since last time.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${T3DP_VENV:-.venv}
DEB_PKGS=(libusb-1.0-0 libgl1 libgomp1 libegl1 libosmesa6 libgl1-mesa-dri g++ python3-venv)

say() { printf '[setup] %s\n' "$*" >&2; }

missing=()
if command -v dpkg >/dev/null 2>&1; then
  for p in "${DEB_PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
fi
if ((${#missing[@]})); then
  say "installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

if [ ! -x "$VENV/bin/python" ]; then
  PY=${T3DP_PYTHON:-}
  if [ -z "$PY" ]; then
    for c in python3.11 python3.12 python3; do command -v "$c" >/dev/null 2>&1 && { PY=$c; break; }; done
  fi
  [ -n "$PY" ] || { say "no python3.11/python3.12 found: install Python 3.11"; exit 1; }
  ver=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
  case "$ver" in 3.11|3.12) ;; *) say "Python $ver found; t3dp needs 3.11 or 3.12 (set T3DP_PYTHON)"; exit 1;; esac
  say "creating $VENV with $PY ($ver)"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip
fi

# Re-install when the pins or the set of top-level packages change (the editable finder maps them at install time).
stamp_key=$( (cat pyproject.toml constraints.txt; ls -d */__init__.py 2>/dev/null) | sha256sum | cut -c1-16)
stamp="$VENV/.t3dp-installed-$stamp_key"
if [ ! -f "$stamp" ]; then
  say "installing t3dp and its pinned dependencies (first run: a few minutes)"
  # torch first and alone: 2.13.0 is the CPU build; nothing else may pull another torch.
  "$VENV/bin/python" -m pip install -q -c constraints.txt torch==2.13.0
  "$VENV/bin/python" -m pip install -q -c constraints.txt -e ".[ros,dev,piper]"   # [ros]: ROS 2 Jazzy from PyPI wheels; [piper]: the CAN backend
  rm -f "$VENV"/.t3dp-installed-*
  touch "$stamp"
fi
