#!/usr/bin/env bash
# The whole DAG on the smoke profile (params/smoke.yaml, an overlay on params.yaml) in a scratch
# clone of HEAD. This checkout, its dvc.lock, reports/ and mlflow.db are not touched. In the clone:
# `lada repro --profile smoke` (a `dvc exp run --temp`: docs/profiles.md), `dvc exp apply` of that
# experiment, then scripts/check_reports.py on what it wrote. .ci/run runs it after the tests; by
# hand: `bash scripts/smoke_repro.sh` after `make setup`.
# KEEP=1 keeps the scratch clone for a look (its path is printed); it is removed otherwise.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/lada-smoke.XXXXXX")
[ "${KEEP:-0}" = 1 ] || trap 'rm -rf "$work"' EXIT
git clone -q --no-hardlinks "$root" "$work/repo"
cd "$work/repo"
# this clone's code and store, the checkout's venv; the decimated-mesh cache is content-addressed.
# No LADA_ROOT: the experiment's stages run in the clone's .dvc/tmp/exps and find their params there.
export PATH="${VENV:-$root/.venv}/bin:$PATH" PYTHONPATH="$work/repo"
export LADA_MESH_CACHE="${LADA_MESH_CACHE:-$root/data/meshes}"
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}" HF_HUB_OFFLINE=1
export MLFLOW_DISABLE_TELEMETRY=true DO_NOT_TRACK=1
unset LADA_ROOT MLFLOW_TRACKING_URI LADA_PARAMS_OVERLAY LADA_SEED
start=$(date +%s)
lada repro --profile smoke --name smoke 2>&1 | tee "$work/repro.log"
dvc exp apply -q smoke             # the experiment's params.yaml, dvc.lock, reports and outputs, here
echo "smoke repro: $(grep -c "^Running stage" "$work/repro.log") stages, $(( $(date +%s) - start )) s" \
     "in $work/repo (load average:$(uptime | sed 's/.*load average://'))"
python scripts/check_reports.py "$work/repo"
# The reproducibility contract's first half (docs/measurements.md): on one machine, the same commit
# and params give the same numbers bit for bit. With REPRO_CHECK=1, Table 1's learning chain runs a
# second time from the same frames (its outputs removed; --no-run-cache, or DVC would restore them
# instead of running), and every metric it reports must equal the first run's (wall-clock and
# provenance keys aside). .ci/run sets it: 4/4 metrics files identical on 2026-12-25 (docs/measurements.md).
if [ "${REPRO_CHECK:-0}" = 1 ]; then
  again=(features@libero_goal pretrain@lada finetune@lada-libero eval_libero@lada)
  cp -r reports/metrics "$work/metrics.first"
  rm -rf data/features/libero_goal models/pretrain/lada models/finetune/lada-libero data/eval/libero/lada
  dvc repro -q --no-run-cache "${again[@]}"
  python scripts/compare_metrics.py "$work/metrics.first" reports/metrics --only "${again[@]}"
fi
