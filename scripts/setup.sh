#!/usr/bin/env bash
# Create .venv from scratch with exactly the pins of requirements/constraints.txt.
# Idempotent: a venv whose stamp matches the pin file and pyproject is left as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3.11}
stamp="$VENV/.lada-setup-stamp"
want=$(cat requirements/constraints.txt pyproject.toml | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && "$VENV/bin/python" -c "import lada, torch, open_clip" 2>/dev/null; then
  echo "setup: $VENV is up to date"; exit 0
fi
# MuJoCo renders headless through EGL (Mesa llvmpipe on a CPU machine).
# ldconfig lives in /sbin, which a minimal PATH (env -i, cron) may leave out
ldconfig=$(command -v ldconfig || echo /sbin/ldconfig)
if ! "$ldconfig" -p 2>/dev/null | grep -q libEGL.so.1 && command -v apt-get >/dev/null && [ "$(id -u)" = 0 ]; then
  apt-get update -qq && apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
# torch and torchvision first, pinned, so nothing else can pull a second build of either.
"$VENV/bin/pip" install -q -c requirements/constraints.txt torch torchvision
"$VENV/bin/pip" install -q -c requirements/constraints.txt -e ".[test]"
"$VENV/bin/pip" check
"$VENV/bin/dvc" config --global core.analytics false >/dev/null 2>&1 || true
echo "$want" > "$stamp"
echo "setup: $VENV ready"
