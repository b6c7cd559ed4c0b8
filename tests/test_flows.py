"""pipeline.dvcfile (the stages of DVC's own index, an overlay's too) and the served ``ablations``
deployment run end to end with the real Prefect CLI on a toy git+DVC project."""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from toy_repo import git_dvc_init

from lada.variants import parse_run
from pipeline.dvcfile import load_stages, upstream

BIN = Path(sys.executable).parent

# Trivial one-liners with the stage names of the real dvc.yaml. eval_* crash on their first attempt
# (a marker outside the project records it), as a crashed eval shard would; the flow retries them.
PARAMS = {"seed": 0, "variants": ["lada", "no_aw"], "benchmarks": ["libero", "mimicgen"],
          "pretrain": {"steps": 3}, "eval": {"trials": 2}}
WRITE = "import pathlib,sys; p=pathlib.Path(sys.argv[1]); p.parent.mkdir(parents=True,exist_ok=True); p.write_text(sys.argv[2])"

def _dvc_yaml(crash: str) -> dict:
    w = f'python -c "{WRITE}"'
    return {"stages": {
        "prepare": {"cmd": f"{w} data/prepared.txt ready", "outs": ["data/prepared.txt"]},
        "pretrain": {"foreach": "${variants}", "do": {
            "cmd": f"{w} models/pretrain/${{item}}.txt ${{item}}-${{pretrain.steps}}",
            "deps": ["data/prepared.txt"], "params": ["pretrain.steps"],
            "outs": ["models/pretrain/${item}.txt"]}},
        "finetune": {"matrix": {"variant": "${variants}", "benchmark": "${benchmarks}"},
                     "cmd": f"{w} models/finetune/${{item.variant}}-${{item.benchmark}}.txt ft",
                     "deps": ["models/pretrain/${item.variant}.txt"],
                     "outs": ["models/finetune/${item.variant}-${item.benchmark}.txt"]},
        "eval_libero": {"foreach": "${variants}", "do": {
            "cmd": [f'python -c "{crash}" ${{item}}-libero',          # a list: run in turn, no shell
                    f"{w} reports/metrics/eval_libero@${{item}}.json " + "'{\"sr\": 0.5}'"],
            "deps": ["models/finetune/${item}-libero.txt"], "params": ["eval.trials"],
            "metrics": [{"reports/metrics/eval_libero@${item}.json": {"cache": False}}]}},
        "eval_mimicgen": {"foreach": "${variants}", "do": {
            "cmd": f"{w} reports/metrics/eval_mimicgen@${{item}}.json " + "'{\"sr\": 0.25}'",
            "deps": ["models/finetune/${item}-mimicgen.txt"],
            "metrics": [{"reports/metrics/eval_mimicgen@${item}.json": {"cache": False}}]}},
    }}


def _crash_once(marker_dir: Path) -> str:
    return (f"import pathlib,sys; m=pathlib.Path('{marker_dir}')/sys.argv[1]; "
            "c=m.exists(); m.parent.mkdir(parents=True,exist_ok=True); m.write_text('x'); sys.exit(0 if c else 3)")


def _toy_project(root: Path, markers: Path) -> None:
    root.mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(yaml.safe_dump(PARAMS))
    (root / "dvc.yaml").write_text(yaml.safe_dump(_dvc_yaml(_crash_once(markers)), sort_keys=False, width=1000))
    git_dvc_init(root)


def test_stages_and_their_dag_from_dvcs_index(tmp_path):
    root = tmp_path / "proj"
    _toy_project(root, tmp_path / "markers")
    stages = load_stages(root / "dvc.yaml")
    assert load_stages(root / "dvc.yaml", PARAMS) == stages          # params.yaml's own values: the same index
    assert len(stages) == 1 + 2 + 4 + 2 + 2
    assert stages["pretrain@no_aw"].cmds[0].endswith("models/pretrain/no_aw.txt no_aw-3")
    assert len(stages["eval_libero@lada"].cmds) == 2 and stages["eval_libero@lada"].wdir == "."
    assert stages["eval_libero@lada"].deps == ["models/finetune/lada-libero.txt"]       # params deps left out
    assert stages["eval_mimicgen@lada"].metrics == ["reports/metrics/eval_mimicgen@lada.json"]
    assert upstream(stages, "finetune@no_aw-mimicgen") == {"pretrain@no_aw"}
    assert upstream(stages, "eval_libero@lada") == {"finetune@lada-libero"}
    assert upstream(stages, "prepare") == set()


def test_an_overlay_resolves_its_own_stage_set_and_values(tmp_path):
    """Params other than params.yaml's (an overlay merged in, as the ablations flow passes them):
    DVC resolves the same dvc.yaml with them, so an overlay's variants are the stages planned and
    its values are in the commands; the project's files are left as they were."""
    root = tmp_path / "proj"
    _toy_project(root, tmp_path / "markers")
    before = {p: p.read_bytes() for p in root.iterdir() if p.is_file()}
    stages = load_stages(root / "dvc.yaml", {**PARAMS, "variants": ["lada"], "pretrain": {"steps": 7}})
    assert sorted(stages) == ["eval_libero@lada", "eval_mimicgen@lada", "finetune@lada-libero",
                              "finetune@lada-mimicgen", "prepare", "pretrain@lada"]
    assert stages["pretrain@lada"].cmds[0].endswith("models/pretrain/lada.txt lada-7")
    assert {p: p.read_bytes() for p in root.iterdir() if p.is_file()} == before


def test_ablation_plan_order_and_downstream_closure(tmp_path):
    from pipeline.dvcfile import downstream_closure, topological
    from pipeline.flows import stage_names
    root = tmp_path / "proj"
    _toy_project(root, tmp_path / "markers")
    stages = load_stages(root / "dvc.yaml", PARAMS)
    names = stage_names(["lada", "no_aw"], ["libero", "mimicgen"])
    assert len(names) == 2 + 4 + 4 and set(names) <= set(stages)
    plan = topological(stages, list(reversed(names)))
    for n in plan:                       # every stage after its upstream stages
        assert all(plan.index(u) < plan.index(n) for u in upstream(stages, n) if u in plan), n
    assert downstream_closure(stages, plan, {"pretrain@no_aw"}) == {
        "pretrain@no_aw", "finetune@no_aw-libero", "finetune@no_aw-mimicgen", "eval_libero@no_aw", "eval_mimicgen@no_aw"}
    assert downstream_closure(stages, plan, {"eval_libero@lada"}) == {"eval_libero@lada"}


def test_prune_lock_drops_only_stages_dvc_yaml_no_longer_defines(tmp_path):
    from pipeline.dvcfile import prune_lock
    keep = ("  finetune@lada-libero:\n    cmd: lada finetune --variant lada --benchmark libero\n    deps:\n"
            "    - path: models/pretrain/lada\n      hash: md5\n      md5: 0123abcd.dir\n      size: 35675531\n"
            "      nfiles: 1\n")
    gone = "  finetune@no_scl-mimicgen:\n    cmd: lada finetune --variant no_scl --benchmark mimicgen\n"
    (tmp_path / "dvc.lock").write_text("schema: '2.0'\nstages:\n" + keep + gone)
    assert prune_lock(tmp_path, {"finetune@lada-libero", "tables"}) == ["finetune@no_scl-mimicgen"]
    assert (tmp_path / "dvc.lock").read_text() == "schema: '2.0'\nstages:\n" + keep     # kept text byte for byte
    assert prune_lock(tmp_path, {"finetune@lada-libero"}) == []
    assert prune_lock(tmp_path / "none", set()) == []


def test_dvcfile_reports_what_dvc_cannot_resolve(tmp_path):
    """DVC's own message, prefixed with the project's dvc.yaml (not the scratch copy an overlay uses)."""
    root = tmp_path / "proj"
    _toy_project(root, tmp_path / "markers")
    with pytest.raises(ValueError, match=rf"DVC cannot resolve {re.escape(str(root / 'dvc.yaml'))}: .*pretrain.steps"):
        load_stages(root / "dvc.yaml", {**PARAMS, "pretrain": {}})
    with pytest.raises(FileNotFoundError, match="no dvc.yaml"):
        load_stages(tmp_path / "dvc.yaml")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _get(url: str) -> dict:
    with urllib.request.urlopen(url, timeout=10) as r:
        return json.loads(r.read())


@pytest.mark.slow
def test_served_ablations_deployment_runs_stages_and_dvc_commits(tmp_path):
    from pipeline.flows import _exists, launch, stop_pids
    root = tmp_path / "proj"
    markers = tmp_path / "markers"
    _toy_project(root, markers)
    port = _free_port()
    env_keep = {k: os.environ.get(k) for k in ("PREFECT_HOME", "PREFECT_API_URL", "MLFLOW_TRACKING_URI")}
    os.environ["PREFECT_HOME"] = str(tmp_path / "prefect")
    os.environ.pop("PREFECT_API_URL", None)
    os.environ.pop("MLFLOW_TRACKING_URI", None)    # the flow's parent run goes to <toy>/mlflow.db
    rec = None
    try:
        rec = launch(root, port=port)
        api = rec["api_url"]
        assert rec["server_pid"] and rec["serve_pid"]
        env = {**os.environ, "PREFECT_API_URL": api}
        deadline = time.monotonic() + 90       # the serve process registers the deployment
        while True:
            r = subprocess.run([str(BIN / "prefect"), "deployment", "inspect", "ablations/ablations"],
                               env=env, capture_output=True, text=True)
            if r.returncode == 0:
                break
            assert time.monotonic() < deadline, (tmp_path / "prefect/serve.log").read_text()[-3000:]
            time.sleep(1)
        r = subprocess.run([str(BIN / "prefect"), "deployment", "run", "ablations/ablations",
                            "--params", json.dumps({"variants": ["lada", "no_aw"]}),
                            "--watch", "--watch-timeout", "300"],
                           env=env, capture_output=True, text=True, timeout=330)
        serve_log = (tmp_path / "prefect/serve.log").read_text()
        m = re.search(r"UUID: ([0-9a-f-]{36})", r.stdout)
        assert m, r.stdout + r.stderr
        state = _get(f"{api}/flow_runs/{m.group(1)}")["state"]
        assert state["type"] == "COMPLETED", (state, r.stdout[-2000:], serve_log[-4000:])
        outs = sorted(p for p in (root / "models").rglob("*.txt"))
        mtimes = [p.stat().st_mtime_ns for p in outs]
        # The repro deployment: one `dvc repro` under its own parent run; nothing left to redo.
        r = subprocess.run([str(BIN / "prefect"), "deployment", "run", "repro/repro", "--watch",
                            "--watch-timeout", "200"], env=env, capture_output=True, text=True, timeout=230)
        m = re.search(r"UUID: ([0-9a-f-]{36})", r.stdout)
        assert m, r.stdout + r.stderr
        assert _get(f"{api}/flow_runs/{m.group(1)}")["state"]["type"] == "COMPLETED", r.stdout[-2000:]
        assert [p.stat().st_mtime_ns for p in outs] == mtimes and len(outs) == 6
    finally:
        if rec:
            stop_pids([p for p in (rec["serve_pid"], rec["server_pid"]) if p])
        for k, v in env_keep.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    for pid in (rec["serve_pid"], rec["server_pid"]):
        assert not _exists(pid), f"pid {pid} still running"

    stages = load_stages(root / "dvc.yaml", PARAMS)
    expected = [n for n in stages if n != "prepare"]
    for name in expected + ["prepare"]:
        for out in stages[name].outs:
            assert (root / out.path).exists(), f"{name}: {out.path} missing"
    assert (root / "models/pretrain/no_aw.txt").read_text() == "no_aw-3"
    assert json.loads((root / "reports/metrics/eval_libero@lada.json").read_text()) == {"sr": 0.5}
    assert sorted(p.name for p in markers.iterdir()) == ["lada-libero", "no_aw-libero"]   # crashed, retried
    st = subprocess.run([str(BIN / "dvc"), "status", "--json"], cwd=root, capture_output=True, text=True, check=True)
    assert json.loads(st.stdout or "{}") == {}, st.stdout
    lock = yaml.safe_load((root / "dvc.lock").read_text())["stages"]
    assert set(expected) | {"prepare"} <= set(lock)
    # Each flow run was grouped under one MLflow parent run in the project's sqlite store.
    import sqlite3
    with sqlite3.connect(root / "mlflow.db") as db:
        rows = sorted(db.execute("select name, status from runs").fetchall())
    assert len(rows) == 2 and rows[0][0].startswith("ablations@") and rows[1][0] == "repro"
    assert {status for _, status in rows} == {"FINISHED"}


def test_real_dvc_yaml_defines_every_stage_of_the_default_ablation_sweep():
    """`prefect deployment run ablations/ablations` with the default params plans
    pretrain@v -> finetune@v-b -> eval_b@v for every variant x benchmark that the DAG evaluates it
    on: each must be a stage of the real dvc.yaml (eval_mimicgen once covered only the study
    variants, and the default sweep failed)."""
    from pipeline.dvcfile import load_stages
    from pipeline.flows import stage_names
    from pipeline.params import load_params

    root = Path(__file__).resolve().parents[1]
    params = load_params(root / "params.yaml")
    stages = load_stages(root / "dvc.yaml", params)
    names = stage_names(params["variants"], params["benchmarks"], params)
    pairs = len(params["variants"]) + len(params["mimicgen_variants"])
    replicas = len(params["runs"]) - len(params["variants"])      # Table 1's seed replicas: LIBERO only
    assert replicas == 2 * len(params["variants"])
    assert len(names) == len(params["runs"]) + 2 * (pairs + replicas)
    assert {"pretrain@no_aw-s2", "finetune@no_aw-s2-libero", "eval_libero@no_aw-s2"} <= set(names)
    assert "eval_mimicgen@lada-s1" not in names
    assert [n for n in names if n not in stages] == []
    features = {f"features@{d}" for d in params["datasets"]}     # the trunk's feature cache
    assert upstream(stages, "finetune@clip_rt-mimicgen") == {"pretrain@clip_rt", "label"} | features
    assert "finetune@no_aw-mimicgen" not in stages and "eval_mimicgen@no_aw" not in stages    # LIBERO-only ablation
    # one study stage per variant writes the multi-task study's three single-task fine-tunes
    assert len([o for o in stages["finetune_study@lada"].outs if o.path.startswith("models/finetune/lada-")]) == 3
    assert upstream(stages, "finetune_study@lada") == {"pretrain@lada", "label"} | features
    # the generalization bars: each ratio's fine-tune at Table 1's budget, Table 1's model, the control
    bars = {f"finetune@lada-{b}" for b in params["generalization"]["models"].values()}
    assert upstream(stages, "eval_generalization@lada") == bars
    assert "finetune@lada-libero" in bars and len(bars) == 5
    assert upstream(stages, "mimicgen_multitask@clip_rt") == {"finetune_study@clip_rt", "eval_mimicgen@clip_rt"}
    # naming a variant the DAG does not evaluate on MimicGen plans a stage that does not exist: the flow refuses it
    assert "eval_mimicgen@no_aw" in stage_names(["no_aw"], ["mimicgen"]) and "eval_mimicgen@no_aw" not in stages
    # a variant asked for by name brings its seed replicas on LIBERO, every one a stage of the DAG
    asked = stage_names(["no_aw"], ["libero", "mimicgen"], None, runs=params["runs"])
    assert {"eval_libero@no_aw-s1", "eval_libero@no_aw-s2", "eval_mimicgen@no_aw"} <= set(asked)
    assert [n for n in asked if n not in stages and "mimicgen" not in n] == []


@pytest.mark.parametrize("overlay", [None, "params/paper.yaml", "params/smoke.yaml", "params/twin.yaml"])
def test_every_profile_fine_tunes_exactly_the_pairs_it_evaluates(overlay):
    """finetune@<v>-<b> (a foreach over params finetune_runs: a matrix of variants x benchmarks would
    add pairs no evaluation reads, e.g. no_aw on MimicGen) exists exactly for the pairs the eval
    stages read: every variant on LIBERO (eval_libero over `variants`), `mimicgen_variants` on
    MimicGen, `twin_variants` on the real-robot twin (eval_twin), `study_variants` on each bar of
    the generalization study (eval_generalization over params generalization.models). And the ablations flow's default plan under the profile is stages of dvc.yaml as DVC
    resolves it with the profile's params."""
    from pipeline.flows import stage_names
    from pipeline.params import load_params

    root = Path(__file__).resolve().parents[1]
    p = load_params(root / "params.yaml", overlay=root / overlay if overlay else None)
    stages = load_stages(root / "dvc.yaml", p)
    want = ({f"finetune@{r}-libero" for r in p["runs"]} | {f"finetune@{v}-mimicgen" for v in p["mimicgen_variants"]}
            | {f"finetune@{v}-twin" for v in p["twin_variants"]}
            | {f"finetune@{v}-{b}" for v in p["study_variants"] for b in p["generalization"]["models"].values()})
    assert {n for n in stages if n.startswith("finetune@")} == want
    assert all(k == f"{r['variant']}-{r['benchmark']}" for k, r in p["finetune_runs"].items())
    assert set(p["mimicgen_variants"]) <= set(p["variants"]) and set(p["study_variants"]) <= set(p["mimicgen_variants"])
    # params runs: every variant's own run, and seed replicas of those variants only, each seed once
    runs = [parse_run(r) for r in p["runs"]]
    assert len(set(p["runs"])) == len(p["runs"]) and set(p["variants"]) <= set(p["runs"])
    assert {v for v, _ in runs} == set(p["variants"])
    seeds = [(v, p["seed"] if s is None else s) for v, s in runs]
    assert len(set(seeds)) == len(seeds), f"a seed replica repeats its variant's top-level seed: {p['runs']}"
    assert {n for n in stages if n.startswith(("pretrain@", "eval_libero@"))} == (
        {f"pretrain@{r}" for r in p["runs"]} | {f"eval_libero@{r}" for r in p["runs"]})
    assert {f"eval_twin@{v}" for v in p["twin_variants"]} == {n for n in stages if n.startswith("eval_twin@")}
    names = stage_names(p["variants"], p["benchmarks"], p)
    assert [n for n in names if n not in stages] == []


def test_bytecode_caches_are_not_part_of_stage_dependency_hashes():
    """Stages list code folders as deps (lada/sim, lada/train, ...); a clean clone writes
    __pycache__ into them while it runs, so unless DVC ignores bytecode the dvc.lock of one checkout
    never matches another (a clean-clone run recorded hashes that a tree without .pyc files read
    as 'modified: lada/sim' for every stage)."""
    root = Path(__file__).resolve().parents[1]
    paths = ["lada/sim/__pycache__/base.cpython-311.pyc", "lada/train/loop.pyc", "lada/sim/base.py", "lada/train/loop.py"]
    out = subprocess.run([str(BIN / "dvc"), "check-ignore", "--non-matching", "--details", *paths],
                         cwd=root, capture_output=True, text=True)
    ignored = {ln.split("\t")[-1] for ln in out.stdout.splitlines() if not ln.startswith("::")}
    assert ignored == set(paths[:2]), out.stdout + out.stderr


# Each stage's code: the library module its command calls (and what that imports, statically),
# plus its own pipeline/stages module. pipeline/tracking.py and pipeline/params.py are left out by
# design: they move metrics and params, they compute no result.
STAGE_CODE = {
    "demos": ["lada/sim/demos.py", "pipeline/stages/demos.py"],
    "ingest": ["lada/data/ingest.py", "pipeline/stages/data.py"],
    "label": ["lada/data/label.py", "pipeline/stages/data.py"],
    "features": ["lada/data/features.py", "pipeline/stages/features.py"],
    "pretrain": ["lada/train/pretraining.py", "pipeline/stages/train.py"],
    "finetune": ["lada/train/finetuning.py", "pipeline/stages/train.py"],
    "finetune_study": ["lada/train/finetuning.py", "pipeline/stages/train.py"],
    "eval_libero": ["lada/sim/rollout.py", "lada/policy.py", "pipeline/stages/evaluate.py"],
    "eval_mimicgen": ["lada/sim/rollout.py", "lada/policy.py", "pipeline/stages/evaluate.py"],
    "eval_generalization": ["lada/sim/rollout.py", "lada/policy.py", "pipeline/stages/studies.py", "pipeline/stages/evaluate.py"],
    "mimicgen_multitask": ["lada/sim/rollout.py", "lada/policy.py", "pipeline/stages/studies.py", "pipeline/stages/evaluate.py"],
    "experts_robustness": ["lada/sim/demos.py", "pipeline/stages/robustness.py"],
    "eval_robustness": ["lada/sim/rollout.py", "lada/sim/demos.py", "lada/policy.py", "pipeline/stages/robustness.py",
                        "pipeline/stages/evaluate.py"],
    "eval_twin": ["lada/sim/rollout.py", "lada/sim/demos.py", "lada/policy.py", "pipeline/stages/robustness.py",
                  "pipeline/stages/evaluate.py"],
    "embeddings": ["lada/embeddings.py", "pipeline/stages/embeddings.py"],
    "tables": ["lada/report.py", "lada/report_robustness.py", "pipeline/stages/report.py"],
}


def _code_closure(root: Path, entries: list[str]) -> set[str]:
    import modulefinder
    found = set(entries)
    for entry in entries:
        if not entry.startswith("lada/"):
            continue
        mf = modulefinder.ModuleFinder(path=[str(root)], excludes=["torch", "numpy"])
        mf.run_script(str(root / entry))   # scans every code object, so function-level imports count
        found |= {str(Path(m.__file__).relative_to(root)) for n, m in mf.modules.items()
                  if n.startswith("lada") and m.__file__ and Path(m.__file__).name != "__init__.py"}
    return found


def test_every_stage_depends_on_the_code_it_runs():
    """A change to any module a stage's command imports must re-run that stage (FinetuneDataset in
    lada/data/frames.py once fed every training stage without being a dep of one)."""
    from pipeline.params import load_params, load_profile
    root = Path(__file__).resolve().parents[1]
    stages = load_stages(root / "dvc.yaml", load_params(root / "params.yaml"))
    stages |= load_stages(root / "dvc.yaml", load_profile("twin", root))   # eval_twin: the twin overlay's
    assert {n.split("@")[0] for n in stages} == set(STAGE_CODE)
    closures = {group: _code_closure(root, entries) for group, entries in STAGE_CODE.items()}
    missing = {}
    for name, st in stages.items():
        deps = [d.rstrip("/") for d in st.deps]
        uncovered = sorted(f for f in closures[name.split("@")[0]]
                           if not any(f == d or f.startswith(d + "/") for d in deps))
        if uncovered:
            missing[name] = uncovered
    assert missing == {}


def test_stage_commands_run_without_a_shell_and_names_are_checked(tmp_path):
    """A params value interpolated into a stage command (a variant named by a Prefect-supplied
    overlay) cannot add a shell command: commands run as argument lists; unknown or unsafe
    variant and benchmark names are refused before anything runs."""
    from pipeline.flows import _run_cmd, check_names
    evil = "lada; touch injected #"
    code = "import pathlib,sys; pathlib.Path('args.txt').write_text(repr(sys.argv[1:]))"
    _run_cmd("pretrain@x", [f'python -c "{code}" --variant {evil}'], str(tmp_path), {}, [])
    assert not (tmp_path / "injected").exists()
    assert (tmp_path / "args.txt").read_text() == repr(["--variant", "lada;", "touch", "injected", "#"])
    with pytest.raises(ValueError, match="unknown variant"):
        check_names([evil], ["libero"], {})
    with pytest.raises(ValueError, match="unknown benchmark"):
        check_names(["lada"], ["libero && touch x"], {"finetune": {"benchmarks": {"libero && touch x": {}}}})
    with pytest.raises(ValueError, match="unknown benchmark"):
        check_names(["lada"], ["other"], {"finetune": {"benchmarks": {"libero": {}}}})
    check_names(["lada", "clip_rt"], ["libero", "mimicgen"], {})


def test_stage_output_reaches_the_log_while_the_stage_runs(tmp_path):
    """The child waits for a file that only the line handler creates on its first line: if lines were
    handed over after the process ended (subprocess.run), it would time out and exit 3."""
    from pipeline.flows import stream_command
    flag = tmp_path / "seen"
    child = ("import pathlib,sys,time; print('first', flush=True); p=pathlib.Path(sys.argv[1]); t=time.time()\n"
             "while not p.exists():\n    time.sleep(0.05)\n    if time.time()-t > 20: sys.exit(3)\n"
             "print('second'); print('oops', file=sys.stderr); sys.exit(4)")
    seen = []

    def on_line(line):
        seen.append(line)
        if line == "first":
            flag.write_text("x")

    code, out = stream_command([sys.executable, "-c", child, str(flag)], str(tmp_path),
                               dict(os.environ, PYTHONUNBUFFERED="1"), on_line)   # as _run_cmd sets it
    assert code == 4                                       # its own exit code: it did not time out
    assert seen == ["first", "second", "oops"] and out == "first\nsecond\noops\n"


def test_upstream_is_dvcs_own_graph_for_every_stage_of_dvc_yaml():
    """The scheduler starts a stage once its upstream stages are done, so upstream() must have every
    edge of DVC's graph, including a dep on a folder that holds another stage's out (label on
    data/frames, the ingests' outs inside it): that edge was missing once and label ran first."""
    from dvc.repo import Repo
    root = Path(__file__).resolve().parents[1]
    stages = load_stages(root / "dvc.yaml")
    with Repo(str(root)) as repo:
        graph = repo.index.graph          # an edge runs from a stage to each stage it depends on
        dvc_up = {st.name: {s.name for s in graph.successors(st) if getattr(s, "name", None) in stages}
                  for st in graph.nodes if getattr(st, "name", None) in stages}
    assert set(dvc_up) == set(stages)
    assert {n: upstream(stages, n) for n in stages} == dvc_up
    assert {f"ingest@{d}" for d in yaml.safe_load((root / "params.yaml").read_text())["datasets"]} <= dvc_up["label"]
