"""Profiles are overlays on params.yaml (params/paper.yaml, params/smoke.yaml: only what differs),
applied by `lada repro --profile NAME` as `dvc exp run --set-param` overrides (docs/profiles.md)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline import params as P

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
BASE = {"seed": 0, "model": {"dim": 8, "depth": 2, "pretrained": None},
        "pretrain": {"steps": 300, "sources": {"a": "data/labelled/a", "b": "data/labelled/b"},
                     "edges": [1, 2, 3]}}


# ---------------------------------------------------------------- the overlay rules

def test_overlay_overrides_merges_mappings_and_replaces_everything_else():
    got = P.apply_overlay(BASE, {"model": {"dim": 768, "pretrained": "ck.pt"}, "pretrain": {"edges": [9]}})
    assert got == {"seed": 0, "model": {"dim": 768, "depth": 2, "pretrained": "ck.pt"},
                   "pretrain": {"steps": 300, "sources": BASE["pretrain"]["sources"], "edges": [9]}}
    assert BASE["model"]["dim"] == 8                                     # inputs are not modified
    # null is a value, not a removal
    assert P.apply_overlay(BASE, {"model": {"dim": None}})["model"] == {"dim": None, "depth": 2, "pretrained": None}
    # a mapping over a non-mapping (or the reverse) replaces it whole
    assert P.apply_overlay(BASE, {"pretrain": {"edges": {"x": 1}}})["pretrain"]["edges"] == {"x": 1}
    assert P.apply_overlay(BASE, {"model": 5})["model"] == 5


def test_overlay_adds_with_plus_and_removes_with_tilde():
    got = P.apply_overlay(BASE, {"pretrain": {"sources": {"~a": None, "+c": "data/labelled/c"},
                                              "+weights": {"b": 1.0, "c": 2.0}}, "~seed": None})
    assert got == {"model": BASE["model"],
                   "pretrain": {"steps": 300, "sources": {"b": "data/labelled/b", "c": "data/labelled/c"},
                                "edges": [1, 2, 3], "weights": {"b": 1.0, "c": 2.0}}}
    # in YAML: `~key:` is the key with an explicit null
    assert P.apply_overlay(BASE, yaml.safe_load("pretrain: {~steps: , edges: [1]}"))["pretrain"] == \
        {"sources": BASE["pretrain"]["sources"], "edges": [1]}


@pytest.mark.parametrize("overlay, match", [
    ({"pretrain": {"stepz": 3}}, r"pretrain\.stepz is not a key of params\.yaml .*'\+stepz'"),
    ({"modle": {"dim": 3}}, r"modle is not a key"),
    ({"pretrain": {"sources": {"+a": "x"}}}, r"\+pretrain\.sources\.a adds a key params\.yaml already has"),
    ({"pretrain": {"~sourcez": None}}, r"~pretrain\.sourcez removes a key params\.yaml does not have"),
    ({"~seed": 1}, r"~seed removes the key and takes no value"),
    ({"seed": 1, "~seed": None}, r"seed is given twice"),
    ({"+extra": {"~x": None}}, r"extra\.~x: '~' marks a key"),
    ({"seed": {"+x": 1}}, r"seed\.\+x: '\+' marks a key"),
])
def test_overlay_mistakes_are_errors_naming_the_key_path(overlay, match):
    with pytest.raises(P.OverlayError, match=match):
        P.apply_overlay(BASE, overlay, "params/x.yaml")


def test_load_params_applies_an_overlay_by_the_same_rules(tmp_path, monkeypatch):
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(BASE))
    (tmp_path / "ov.yaml").write_text("model: {dim: 768}\npretrain: {~edges: }\n")
    (tmp_path / "typo.yaml").write_text("model: {dims: 768}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LADA_ROOT", raising=False)
    monkeypatch.delenv("LADA_SEED", raising=False)
    monkeypatch.setenv(P.OVERLAY_ENV, "ov.yaml")
    got = P.load_params()
    assert got["model"]["dim"] == 768 and "edges" not in got["pretrain"]
    monkeypatch.setenv(P.OVERLAY_ENV, "typo.yaml")
    with pytest.raises(P.OverlayError, match=r"typo\.yaml: model\.dims is not a key"):
        P.load_params()


def test_profile_names_resolve_under_params_and_unknown_ones_list_the_known(tmp_path):
    assert P.profile_path("paper", ROOT) == ROOT / "params" / "paper.yaml"
    assert P.profile_path("params/smoke.yaml", ROOT) == ROOT / "params" / "smoke.yaml"
    with pytest.raises(ValueError, match=r"unknown profile 'papr'; known: paper, smoke"):
        P.profile_path("papr", ROOT)
    with pytest.raises(ValueError, match="profile file not found"):
        P.profile_path(tmp_path / "none.yaml", ROOT)


# ---------------------------------------------------------------- the overlays -> dvc exp run --set-param

def _dvc_writes(base: dict, overrides: list[str], tmp_path: Path) -> dict:
    from dvc.utils.hydra import apply_overrides
    f = tmp_path / "params.yaml"
    f.write_text(yaml.safe_dump(base, sort_keys=False))
    apply_overrides(f, overrides)
    return yaml.safe_load(f.read_text())


def test_set_param_overrides_are_what_dvc_applies(tmp_path):
    base = {"a": {"b": 1, "lada-libero": {"x": 1}, "gone": 2}, "s": "x", "l": [1, 2], "d": {"k": 1}}
    target = {"a": {"b": 0.0001, "lada-libero": {"x": 2, "y": [1, "q"]}, "n": None, "new": {"k": {}}},
              "s": "it's a, b: [c] = null", "f": "0.1", "l": {"x": True}, "d": 3,
              "t": ["true", "1", "null", 1.5, -3, 7], "e": {}}
    ov = P.set_param_overrides(base, target)
    assert "~a.gone" in ov and "a.b=0.0001" in ov and "+a.n=null" in ov and "~l" in ov and "+l={x: true}" in ov
    assert P.same(_dvc_writes(base, ov, tmp_path), target)
    P.check_overrides_with_dvc(tmp_path / "params.yaml", [], P.read_yaml(tmp_path / "params.yaml"))
    assert P.set_param_overrides(target, target) == []


def test_what_set_param_cannot_say_is_an_error_not_a_silent_change(tmp_path):
    with pytest.raises(P.OverlayError, match="cannot be written in a `dvc exp run --set-param`"):
        P.set_param_overrides({"r": {"a b": 1}}, {"r": {"a b": 2}})
    assert P.set_param_overrides({"r": {"a b": 1}, "x": 1}, {"r": {"a b": 1}, "x": 2}) == ["x=2"]
    with pytest.raises(P.OverlayError, match="backslash"):
        P.set_param_overrides({"x": "a"}, {"x": "C:\\data"})
    # DVC writes 1e-05 as `1e-05`, which YAML 1.1 (PyYAML, the stages' reader) reads as a string
    (tmp_path / "params.yaml").write_text("x: 0.5\n")
    ov = P.set_param_overrides({"x": 0.5}, {"x": 1e-05})
    with pytest.raises(P.OverlayError, match=r"differently from the profile at x"):
        P.check_overrides_with_dvc(tmp_path / "params.yaml", ov, {"x": 1e-05})
    # DVC re-dumps the whole file: a flow mapping with long spaced keys wraps a key and breaks it
    (tmp_path / "params.yaml").write_text(
        'x: 1\nr: {"push the plate to the front of the stove": 0.0, "put the wine bottle on top of the cabinet": 0.0}\n')
    with pytest.raises(P.OverlayError, match="does not parse .*block style"):
        P.check_overrides_with_dvc(tmp_path / "params.yaml", ["x=2"], {})


@pytest.mark.parametrize("profile", ["paper", "smoke", "twin"])
def test_each_profile_is_what_dvc_exp_run_writes_into_params_yaml(profile, tmp_path):
    """The profile's overrides, applied by DVC's own --set-param code to the real params.yaml,
    give exactly params.yaml + overlay, read back by the stages' YAML reader."""
    current = P.read_yaml(ROOT / "params.yaml")
    target = P.load_profile(profile, ROOT)
    ov = P.set_param_overrides(current, target)
    assert ov and all(o.startswith(("~", "+")) or "=" in o for o in ov)
    P.check_overrides_with_dvc(ROOT / "params.yaml", ov, target)


# ---------------------------------------------------------------- the profiles

def test_the_twin_chain_is_the_twin_overlays_alone():
    """The default DAG leaves Table R2's chain out (issue 19's time budget); params/twin.yaml adds
    exactly that chain: its demonstrations, dataset, fine-tune and eval_twin@lada, nothing else."""
    from pipeline.dvcfile import load_stages
    base, twin = P.read_yaml(ROOT / "params.yaml"), P.load_profile("twin", ROOT)
    assert base["twin_variants"] == [] and "CubeInBox" not in base["demos"]["corpora"]
    default, with_twin = load_stages(ROOT / "dvc.yaml", base), load_stages(ROOT / "dvc.yaml", twin)
    assert not any("twin" in n or "CubeInBox" in n for n in default)
    added = set(with_twin) - set(default)
    assert {"demos@CubeInBox", "finetune@lada-twin", "eval_twin@lada"} <= added
    assert all("CubeInBox" in n or "twin" in n for n in added) and set(default) <= set(with_twin)


def test_the_paper_profile_is_the_paper_scale():
    """Key facts of params.yaml + params/paper.yaml (the overlay replaced a full copy; at the
    conversion the merge equalled that copy exactly)."""
    p = P.load_profile("paper", ROOT)
    assert p["profile"].startswith("paper") and p["model"]["clip_model"] == "ViT-L-14"
    assert p["model"]["pretrained"] == "checkpoints/open_clip_ViT-L-14-openai.pt"
    assert p["render"] == {"reflections": True, "multisample": True, "meshes": "full",
                           "image_size": {"libero": 256, "mimicgen": 84}}
    oxe = {"fractal20220817_data", "bridge_orig", "taco_play", "furniture_bench"}
    assert set(p["pretrain"]["sources"]) == oxe == set(p["pretrain"]["source_weights"]) == set(p["embeddings"]["datasets"])
    assert not any(k.startswith("libero") and not k.endswith("_no_noops") for k in p["datasets"])
    assert set(p["demos"]["corpora"]) == set(p["finetune"]["benchmarks"]["mimicgen"]["sources"]) | {"CubeInBox"}
    assert p["demos"]["corpora"]["CubeInBox"]["per_task"] == 100 and p["twin"]["trials"] == 50   # §4.4's 100 demos
    assert p["twin_variants"] == ["lada"] and p["finetune_runs"]["lada-twin"] == {"variant": "lada", "benchmark": "twin"}
    mimicgen = {k: c for k, c in p["demos"]["corpora"].items() if k != "CubeInBox"}
    assert len(mimicgen) == 9 and {c["per_task"] for c in mimicgen.values()} == {1000}
    assert "soft_weights" not in p["pretrain"] and "threads" not in p["pretrain"] and "threads" not in p["finetune"]
    assert (p["pretrain"]["steps"], p["pretrain"]["batch_size"], p["finetune"]["steps"]) == (100000, 1024, 30000)
    for name, b in p["finetune"]["benchmarks"].items():
        assert "steps" not in b, name                                  # every benchmark: finetune.steps
        assert all(s.endswith("_no_noops") for s in b["sources"] if s.startswith("libero")), name
    assert "task_ratio" not in p["finetune"]["benchmarks"]["libero"]
    # the generalization study: the held-out instructions at 0 as in the default, all of LIBERO-Goal's
    # other tasks at the ratio, and Table 1's recipe without the held-out pair as the 100 % bar
    b = p["finetune"]["benchmarks"]
    assert b["goal_r20"]["task_ratio"] == P.read_yaml(ROOT / "params.yaml")["finetune"]["benchmarks"]["goal_r20"]["task_ratio"]
    assert b["goal_r20"]["source_ratio"] == {"libero_goal_no_noops": 0.2}
    assert b["goal_counterpart"]["exclude_instructions"] == p["generalization"]["cross_task"] + p["generalization"]["similar_task"]
    assert p["generalization"]["models"]["r100"] == "goal_counterpart" and p["generalization"]["models"]["control"] == "libero"
    assert p["eval"]["libero"]["tasks"] is None and "tasks" in p["eval"]["libero"]        # null: every task
    assert p["eval"]["libero"]["trials"] == p["eval"]["mimicgen"]["trials"] == p["generalization"]["trials"] == 50
    assert "envs_per_worker" not in p["eval"]["libero"] and len(p["eval"]["mimicgen"]["suites"]) == 9
    assert not any("envs_per_worker_by_variant" in p["eval"][b] for b in ("libero", "mimicgen"))
    assert p["generalization"]["ratios"] == [0, 20, 50, 100]
    assert p["mimicgen_variants"] == p["variants"] == ["lada", "no_scl", "no_aw", "clip_rt"]


def test_every_evaluation_stage_batches_the_variants_the_params_name():
    """eval.<benchmark>.envs_per_worker_by_variant gives a variant its own envs per worker, in
    every stage that rolls out (they all take their section from eval_section); a bad value is a
    clear error naming the key."""
    import typer

    from pipeline.stages.evaluate import eval_section
    from pipeline.stages.robustness import _robustness_setup

    p = P.read_yaml(ROOT / "params.yaml")
    for bench in ("libero", "mimicgen"):
        assert eval_section(p, bench, "clip_rt")["envs_per_worker"] == 4
        assert eval_section(p, bench, "lada")["envs_per_worker"] == 1
        assert "envs_per_worker_by_variant" not in eval_section(p, bench, "lada")
    assert _robustness_setup(p, "clip_rt")[-1]["envs_per_worker"] == 4
    assert _robustness_setup(p, None)[-1]["envs_per_worker"] == 1       # the experts: no policy to batch
    bad = {"eval": {"libero": {"envs_per_worker_by_variant": {"clip_rt": 0}}}}
    with pytest.raises(typer.BadParameter, match="envs_per_worker_by_variant.clip_rt"):
        eval_section(bad, "libero", "clip_rt")


def test_overlays_hold_only_differences():
    """No overlay entry restates a value params.yaml already has."""
    base = P.read_yaml(ROOT / "params.yaml")

    def restated(b, ov, path=""):
        for k, v in ov.items():
            mark, key = P._marker(k)
            if mark:
                continue
            if isinstance(v, dict) and isinstance(b[key], dict):
                yield from restated(b[key], v, f"{path}{key}.")
            elif P.same(b[key], v):
                yield f"{path}{key}"
    for name in ("paper", "smoke"):
        assert list(restated(base, P.read_yaml(ROOT / "params" / f"{name}.yaml"))) == [], name


def _check_profile(p: dict) -> None:
    """The project's own checks of a params set, as the stages run them: the training configs of
    every variant and benchmark, render options and frame sizes, the evaluation requests; and
    the data flow between the stages (every source is ingested, every ingest recorded)."""
    import typer

    from lada.train import PretrainConfig
    from pipeline.stages.evaluate import check_request
    from pipeline.stages.train import _finetune_config

    P.render_options(p)
    for suite in [*p["demos"]["corpora"], *p["eval"]["libero"]["suites"], *p["eval"]["mimicgen"]["suites"]]:
        P.image_size(p, suite)
    for v in p["variants"]:
        PretrainConfig.from_dict({**{k: x for k, x in p["pretrain"].items() if k != "variants"}, "seed": p["seed"],
                                  "variant": v, "model": p["model"], "primitives": p["primitives"]})
        for b in p["finetune"]["benchmarks"]:
            _finetune_config(p, Path("params.yaml"), v, b, None)
    for bench in ("libero", "mimicgen"):
        section = p["eval"][bench]
        tasks = section.get("tasks")
        try:
            check_request(bench, p["variants"][0], section["suites"], tasks, section["trials"], section["workers"], p, None)
        except typer.Exit as e:                                         # check_request's one-line exit 2
            raise AssertionError(f"eval.{bench} is not a valid request (exit {e.exit_code})") from None
    labelled = {f"data/labelled/{d}" for d in p["datasets"]}
    # the benchmarks the DAG's `lada finetune` commands name (the default's twin: none of them)
    import shlex
    from pipeline.dvcfile import load_stages
    used = set()
    for st in load_stages(ROOT / "dvc.yaml", p).values():
        for argv in (shlex.split(c) for c in st.cmds):
            if argv[:2] == ["lada", "finetune"]:
                used |= set(argv[argv.index("--benchmark") + 1].split(","))
    assert used <= set(p["finetune"]["benchmarks"]), used - set(p["finetune"]["benchmarks"])
    runs = [p["pretrain"], *(b for k, b in p["finetune"]["benchmarks"].items() if k in used)]
    assert {s for r in runs for s in r["sources"].values()} <= labelled
    for name, d in p["datasets"].items():
        if d["source"].startswith("data/demos/"):
            assert d["source"].split("/")[2] in p["demos"]["corpora"], name
    assert set(p["embeddings"]["datasets"]) <= set(p["pretrain"]["sources"])
    assert set(p["multitask"]["tasks"].values()) <= set(p["eval"]["mimicgen"]["suites"])
    bars = p["generalization"]["models"]
    assert {f"r{r}" for r in p["generalization"]["ratios"]} <= set(bars)
    assert set(bars.values()) <= set(p["finetune"]["benchmarks"])
    # every bar's model is trained for each variant the study compares (finetune_runs)
    assert {(v, b) for v in p["study_variants"] for b in bars.values()} <= {
        (r["variant"], r["benchmark"]) for r in p["finetune_runs"].values()}
    assert set(p["study_variants"]) <= set(p["mimicgen_variants"]) <= set(p["variants"])


def test_the_smoke_profile_passes_the_projects_checks_and_resolves_in_dvc(tmp_path):
    """params.yaml + params/smoke.yaml: every config the stages build from it validates, and DVC
    resolves dvc.yaml against it with every params key its stages list present."""
    p = P.load_profile("smoke", ROOT)
    assert p["profile"].startswith("smoke")
    _check_profile(p)
    _check_profile(P.read_yaml(ROOT / "params.yaml"))                 # the same checks pass on the default
    shutil.copy(ROOT / "dvc.yaml", tmp_path / "dvc.yaml")
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(p, sort_keys=False))
    from dvc.dependency.param import ParamsDependency
    from dvc.repo import Repo
    Repo.init(str(tmp_path), no_scm=True).close()
    with Repo(str(tmp_path)) as repo:
        stages = list(repo.index.stages)
        listed = {k for s in stages for d in s.deps if isinstance(d, ParamsDependency) for k in d.params}
    names = {s.name for s in stages}
    assert {f"demos@{c}" for c in p["demos"]["corpora"]} <= names and f"eval_libero@{p['variants'][0]}" in names
    assert {"label", "embeddings", "tables"} <= names
    for key in listed:
        P.get_key(p, key)                                               # DVC fails a stage whose params key is missing


# ---------------------------------------------------------------- the command and its provenance

def _lada(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess[str]:
    """``lada ARGS`` with ``env`` on top of this environment (a None value removes the variable)."""
    full = {**os.environ, **(env or {})}
    return subprocess.run([str(BIN / "lada"), *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env={k: v for k, v in full.items() if v is not None})


def test_lada_repro_refuses_an_unknown_profile_or_a_typo_in_one_line(tmp_path):
    r = _lada("repro", "--profile", "papr", cwd=ROOT)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and "unknown profile 'papr'" in r.stderr
    (tmp_path / "typo.yaml").write_text("pretrain: {stepz: 3}\n")
    r = _lada("repro", "--profile", str(tmp_path / "typo.yaml"), cwd=ROOT)
    assert r.returncode == 2 and "pretrain.stepz is not a key of params.yaml" in r.stderr
    r = _lada("repro", "--workspace", cwd=ROOT)
    assert r.returncode == 2 and "go with --profile" in r.stderr


def _git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout


def _tiny_project(tmp_path: Path) -> Path:
    """A DVC project of one stage that writes the params and environment it ran with."""
    root = tmp_path / "proj"
    (root / "params").mkdir(parents=True)
    (root / "params.yaml").write_text("profile: default\nsteps: 300\nsources:\n  a: data/a\n  b: data/b\n")
    (root / "params" / "tiny.yaml").write_text("profile: tiny\nsteps: 3\nsources: {~b: , +c: data/c}\n")
    script = ("import json, os, subprocess, sys, yaml; sys.path.insert(0, os.environ['LADA_SRC']); "
              "from pipeline.params import git_info, load_params; "
              "p = load_params(); g = git_info(); "
              "json.dump({'params': p, 'dirty': g.dirty, 'env': {k: os.environ.get(k) for k in "
              "('LADA_ROOT', 'LADA_PROFILE', 'DVC_EXP_NAME', 'MLFLOW_TRACKING_URI')}}, open('out.json', 'w'))")
    (root / "run.py").write_text(script + "\n")
    (root / "dvc.yaml").write_text(
        "stages:\n  run:\n    cmd: python run.py\n    deps: [run.py]\n    params: [profile, steps, sources]\n"
        "    outs:\n      - out.json:\n          cache: false\n")
    _git(root, "init", "-q")
    _git(root, "config", "user.email", "t@example.com")
    _git(root, "config", "user.name", "t")
    subprocess.run([str(BIN / "dvc"), "init", "-q"], cwd=root, check=True)
    subprocess.run([str(BIN / "dvc"), "config", "core.analytics", "false"], cwd=root, check=True)
    _git(root, "add", "-A")
    _git(root, "commit", "-qm", "tiny")
    return root


def test_lada_repro_profile_runs_a_dvc_experiment_with_the_overlay_in_params_yaml(tmp_path):
    """`lada repro --profile tiny`: a `dvc exp run --temp` whose stage sees params.yaml + overlay
    (DVC records exactly that in the experiment), not tagged dirty, with this checkout untouched;
    `--workspace` runs it here, and again (an interrupted run resumed) with nothing re-applied."""
    root = _tiny_project(tmp_path)
    env = {"LADA_TRACKING": "0", "LADA_SRC": str(ROOT), "LADA_ROOT": str(root), "DVC_NO_ANALYTICS": "1",
           "MLFLOW_TRACKING_URI": None}
    before = (root / "params.yaml").read_text()
    r = _lada("repro", "--profile", "tiny", "--name", "t1", cwd=root, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (root / "params.yaml").read_text() == before and not (root / "out.json").exists()
    assert _git(root, "status", "--porcelain", "--untracked-files=no") == ""
    want = {"profile": "tiny", "steps": 3, "sources": {"a": "data/a", "c": "data/c"}}
    ref = next(line.split()[-1] for line in _git(root, "show-ref").splitlines() if line.endswith("/t1"))
    assert yaml.safe_load(_git(root, "show", f"{ref}:params.yaml")) == want          # what DVC records
    out = json.loads(_git(root, "show", f"{ref}:out.json"))
    assert out["params"] == want and out["dirty"] is False
    assert out["env"]["LADA_ROOT"] is None and out["env"]["LADA_PROFILE"] == "params/tiny.yaml"
    assert out["env"]["DVC_EXP_NAME"] == "t1"
    assert out["env"]["MLFLOW_TRACKING_URI"] == f"sqlite:///{root.resolve() / 'mlflow.db'}"

    r = _lada("repro", "--profile", "tiny", "--workspace", "--name", "t2", cwd=root, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert yaml.safe_load((root / "params.yaml").read_text()) == want
    assert json.loads((root / "out.json").read_text())["params"] == want
    r = _lada("repro", "--profile", "tiny", "--workspace", "--name", "t3", cwd=root, env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert yaml.safe_load((root / "params.yaml").read_text()) == want


def test_git_info_counts_params_yaml_clean_only_when_it_is_heads_plus_the_named_profile(tmp_path, monkeypatch):
    root = _tiny_project(tmp_path)
    monkeypatch.delenv(P.PROFILE_ENV, raising=False)
    base = P.read_yaml(root / "params.yaml")
    target = P.load_profile("tiny", root)
    from dvc.utils.hydra import apply_overrides
    apply_overrides(root / "params.yaml", P.set_param_overrides(base, target))      # as dvc exp run writes it
    assert P.git_info(root).dirty is True                                            # no profile named
    monkeypatch.setenv(P.PROFILE_ENV, "params/tiny.yaml")
    assert P.git_info(root).dirty is False
    monkeypatch.setenv(P.PROFILE_ENV, "params/paper.yaml")                           # not this profile
    assert P.git_info(root).dirty is True
    monkeypatch.setenv(P.PROFILE_ENV, "params/tiny.yaml")
    (root / "params.yaml").write_text((root / "params.yaml").read_text().replace("steps: 3", "steps: 4"))
    assert P.git_info(root).dirty is True                                            # profile + an edit
    (root / "params.yaml").write_text(yaml.safe_dump(target))
    (root / "params" / "tiny.yaml").write_text("profile: tiny\nsteps: 3\nsources: {~b: , +c: data/c}\n# edit\n")
    assert P.git_info(root).dirty is True                                            # the overlay itself edited


def test_check_reports_wants_each_table_measured_under_the_profile(tmp_path):
    """The smoke profile leaves rows and columns not measured ("—"): scripts/check_reports.py still
    wants every table to hold at least one row measured under the run's profile."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("check_reports", ROOT / "scripts" / "check_reports.py")
    cr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(cr)
    head = "### Table 3: ablation\n\n| Model | Source | Goal |\n|:--|:--|--:|\n"
    measured = "| **LaDA** (ours) | measured · smoke (tiny) · abc1234 · 2026-01-01 | 0.0 (0.0–79.3) |\n"
    unmeasured = "| **w/o AW** (ours) | — | — |\n"
    for name, rows, want in [("ok", measured + unmeasured, []), ("dashes", unmeasured, ["all not measured"]),
                             ("other", measured.replace("smoke (tiny)", "default"), ["does not name the profile", "all not measured"])]:
        md = tmp_path / f"{name}.md"
        md.write_text(head + rows)
        md.with_suffix(".tex").write_text("\\begin{tabular}{l}\\end{tabular}\n")
        problems: list[str] = []
        cr._check_table(md, "smoke (tiny)", problems)
        assert len(problems) == len(want) and all(any(w in p for p in problems) for w in want), (name, problems)


def test_lada_tables_reads_only_the_reports_the_dag_writes(tmp_path, monkeypatch):
    """Reports are git-tracked: under a profile that runs fewer stages (smoke: no no_scl), the
    default's eval_libero@no_scl.json is still in reports/metrics. `lada tables` leaves out what no
    stage of dvc.yaml writes, so the ablation table never shows the default's row beside smoke's."""
    from typer.testing import CliRunner

    from pipeline.cli import app

    def summary(variant: str, profile: str) -> str:
        block = {"episodes": 2, "successes": 1, "success_rate": 0.5, "ci95": [0.09, 0.91]}
        return json.dumps({"benchmark": "libero", "variant": variant, "profile": profile, "commit": "0123456",
                           "dirty": False, "date": "2026-01-01", "per_suite": {"libero_goal": block}})
    metrics = tmp_path / "reports" / "metrics"
    metrics.mkdir(parents=True)
    (metrics / "eval_libero@lada.json").write_text(summary("lada", "smoke (tiny)"))
    (metrics / "eval_libero@no_scl.json").write_text(summary("no_scl", "default (small-scale)"))
    (tmp_path / "params.yaml").write_text("profile: smoke (tiny)\nvariants: [lada]\n")
    (tmp_path / "dvc.yaml").write_text(
        "stages:\n  eval:\n    foreach: ${variants}\n    do:\n      cmd: 'true'\n"
        "      metrics:\n        - reports/metrics/eval_libero@${item}.json:\n            cache: false\n")
    subprocess.run([str(BIN / "dvc"), "init", "-q", "--no-scm"], cwd=tmp_path, check=True)
    monkeypatch.chdir(tmp_path)
    for k in ("LADA_ROOT", "LADA_PARENT_RUN_ID", P.OVERLAY_ENV):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("LADA_TRACKING", "0")
    r = CliRunner().invoke(app, ["tables"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    assert "left out 1 file(s) no stage of dvc.yaml writes: eval_libero@no_scl.json" in r.output
    md = (tmp_path / "reports" / "tables" / "ablation.md").read_text()
    assert "default (small-scale)" not in md and "measured · smoke (tiny) ·" in md
