#!/usr/bin/env bash
# The observation-input measurements of docs/measurements.md ("MimicGen's observation inputs"):
# single-task Stack_D0 fine-tunes reading the agentview frame alone or with the wrist frame and the
# robot state (50 and 150 demonstrations), and Table 1's LaDA model with the robot state, each from
# the pretraining checkpoint of a finished `make repro` workspace and evaluated on the episodes its
# table uses. Usage: bash scripts/obs_inputs_ab.sh WORKSPACE SCRATCH   (about 90 min on 2 cores)
set -euo pipefail
ws=$(cd "$1" && pwd); mkdir -p "$2"; out=$(cd "$2" && pwd)
root=$(cd "$(dirname "$0")/.." && pwd)
export PATH="$root/.venv/bin:$PATH" PYTHONPATH="$root" HF_HUB_OFFLINE=1 MLFLOW_DISABLE_TELEMETRY=true
export MUJOCO_GL="${MUJOCO_GL:-egl}" PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}" LADA_ROOT="$out"
cd "$out"
cp "$root/params.yaml" params.yaml
pre="$ws/models/pretrain/lada/model.pt"
for n in 50 150; do
  lada demos --suite Stack_D0 --tasks 0 --per-task $n --workers 1 --views image,wrist_image \
    --out demos$n/Stack_D0 --metrics m_demos$n.json
  lada ingest --source demos$n/Stack_D0/Stack_D0/1.0.0 --dataset mimicgen_sim --name Stack_D0 --out frames$n/Stack_D0
  lada label --frames frames$n/Stack_D0 --out labelled$n --no-figure
  lada features --frames frames$n/Stack_D0 --out features$n/Stack_D0 --metrics m_features$n.json
done
python - "$out" <<'PY'
import sys, yaml
out = sys.argv[1]
p = yaml.safe_load(open("params.yaml"))
b = p["finetune"]["benchmarks"]
one = lambda n, inputs, steps: {"chunk": 4, "steps": steps, "heldout_fraction": 0.1, "inputs": inputs,
                                "feature_root": f"{out}/features{n}", "sources": {"Stack_D0": f"{out}/labelled{n}/Stack_D0"}}
full = ["image", "wrist_image", "state"]
b.update(st50_image_2k=one(50, ["image"], 2000), st50_all_2k=one(50, full, 2000),
         st50_all_6k=one(50, full, 6000), st150_all_6k=one(150, full, 6000))
yaml.safe_dump(p, open("params_ab.yaml", "w"), sort_keys=False)
PY
for b in st50_image_2k st50_all_2k st50_all_6k st150_all_6k; do
  lada finetune --variant lada --benchmark $b --params params_ab.yaml --pretrained "$pre" --out models/$b \
    --metrics m_ft_$b.json --curves c_ft_$b.csv --log-every 1000
  lada eval --benchmark mimicgen --checkpoint models/$b/model.pt --variant lada --suites Stack_D0 --trials 20 \
    --workers 1 --out eval/$b --metrics m_eval_$b.json
done
# Table 1's model with the robot state: the workspace's data and params, the state added to its fine-tune
cd "$ws"
python - "$out" <<'PY'
import sys, yaml
p = yaml.safe_load(open("params.yaml"))
p["finetune"]["benchmarks"]["libero_state"] = dict(p["finetune"]["benchmarks"]["libero"], inputs=["image", "state"])
yaml.safe_dump(p, open(f"{sys.argv[1]}/params_libero_state.yaml", "w"), sort_keys=False)
PY
LADA_ROOT="$ws" lada finetune --variant lada --benchmark libero_state --params "$out/params_libero_state.yaml" \
  --pretrained "$pre" --out "$out/models/libero_state" --metrics "$out/m_ft_libero_state.json" \
  --curves "$out/c_ft_libero_state.csv" --log-every 2000
LADA_ROOT="$ws" lada eval --benchmark libero --checkpoint "$out/models/libero_state/model.pt" --variant lada \
  --out "$out/eval/libero_state" --metrics "$out/m_eval_libero_state.json"
python -c "import json,sys; [print(f, json.load(open(f))['overall']) for f in sys.argv[1:]]" "$out"/m_eval_*.json
