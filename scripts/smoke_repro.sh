#!/usr/bin/env bash
# The whole DAG on params/smoke.yaml, in a scratch clone of HEAD (this checkout, its dvc.lock,
# reports/ and mlflow.db are not touched), then scripts/check_reports.py on what it wrote.
# By hand: `bash scripts/smoke_repro.sh` after `make setup` (not yet part of .ci/run: see docs/measurements.md).
# KEEP=1 keeps the scratch clone for a look (its path is printed); it is removed otherwise.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/lada-smoke.XXXXXX")
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$work"' EXIT
git clone -q --no-hardlinks "$root" "$work/repo"
cd "$work/repo"
cp params/smoke.yaml params.yaml
# this clone's code and store, the checkout's venv; the decimated-mesh cache is content-addressed
export PATH="${VENV:-$root/.venv}/bin:$PATH" PYTHONPATH="$work/repo" LADA_ROOT="$work/repo"
export LADA_MESH_CACHE="${LADA_MESH_CACHE:-$root/data/meshes}"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}" HF_HUB_OFFLINE=1
export MLFLOW_DISABLE_TELEMETRY=true DO_NOT_TRACK=1
unset MLFLOW_TRACKING_URI
start=$(date +%s)
lada repro
echo "smoke repro: $(( $(date +%s) - start )) s in $work/repo"
python scripts/check_reports.py "$work/repo"
