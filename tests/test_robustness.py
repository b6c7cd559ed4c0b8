"""The robustness stage's pieces without a simulator: the families of params ``robustness``, the
pairing with the unperturbed episodes, and the table `lada tables` writes from the summaries."""

from __future__ import annotations

import json

import pytest

from lada import report_robustness as RR
from pipeline.stages import robustness as S


def test_families_name_one_known_perturbation_each():
    got = S.parse_families({"swap": {"pro": "swap"}, "light": {"perturb": "light:0.5"}})
    assert got == {"swap": {"pro": "swap"}, "light": {"perturb": "light:0.5"}}
    assert S.family_suites(got["swap"], ["libero_goal", "libero_10"]) == ["libero_goal_swap", "libero_10_swap"]
    assert S.family_suites(got["light"], ["libero_goal"]) == ["libero_goal"]
    for bad, words in [({"x": {"pro": "shuffle"}}, ["robustness.families.x", "swap"]),
                       ({"x": {"pro": "swap", "perturb": "light:0.5"}}, ["exactly one"]),
                       ({"x": {"perturb": "glow:1"}}, ["glow"]),
                       ({"x": {"perturb": ["light:0.5", "camera:0.05"]}}, ["one visual perturbation"]),
                       ({}, ["must map"])]:
        with pytest.raises(ValueError) as e:
            S.parse_families(bad)
        assert all(w in str(e.value) for w in words), (bad, str(e.value))


def test_perturbed_episodes_pair_with_the_unperturbed_ones_of_their_base_suite():
    assert S.base_key("libero_goal_swap/1/3") == "libero_goal/1/3"
    assert S.base_key("libero_10/5/0") == "libero_10/5/0"
    unperturbed = {f"libero_goal/1/{i}": int(i < 4) for i in range(20)}     # 4/20 on init 0..19
    perturbed = {f"libero_goal_swap/1/{i}": int(i == 0) for i in range(5)}  # 1/5 on init 0..4
    b = S.paired_block(perturbed, unperturbed, "here")
    assert b["unperturbed"]["episodes"] == 5 and b["unperturbed"]["successes"] == 4
    assert b["drop"]["episodes"] == 5 and b["drop"]["diff"] == pytest.approx(-60.0)
    lo, hi = b["drop"]["ci95"]
    assert -100 <= lo < -60 < hi <= 0
    with pytest.raises(ValueError, match=r"here: no unperturbed episode for \['libero_goal/1/7'\]"):
        S.paired_block({"libero_goal_swap/1/7": 1}, {"libero_goal/1/0": 1}, "here")


def _summary(variant: str, k_swap: int, k_light: int, families=("swap", "light")) -> dict:
    specs = {"swap": {"pro": "swap"}, "light": {"perturb": "light:0.5"}, "camera": {"perturb": "camera:0.05"}}

    def block(k: int) -> dict:
        return {"episodes": 20, "successes": k, "success_rate": k / 20, "ci95": [0.0, 1.0]}

    fams = {f: {"spec": specs[f], "overall": block(k), "unperturbed": block(10), "expert": block(19),
                "drop": {"diff": 5.0 * (k - 10), "ci95": [-40.0, 10.0], "episodes": 20}}
            for f, k in zip(families, (k_swap, k_light))}
    fams = dict(sorted(fams.items()))                       # as the metrics JSON holds them: sorted keys
    return {"family_order": list(families), "benchmark": "robustness", "variant": variant, "profile": "default (small-scale)", "commit": "abc1234" * 6,
            "dirty": False, "date": "2026-12-17T10:00:00+00:00", "families": fams, "_file": f"eval_robustness@{variant}.json"}


def test_the_table_has_a_rate_and_a_paired_drop_per_family_and_the_experts_row():
    metrics = [_summary("lada", 4, 12), _summary("clip_rt", 0, 1)]
    md = RR.render_markdown(metrics, ["lada", "no_scl", "clip_rt"])
    lines = md.splitlines()
    assert lines[0].startswith("### Table R")
    head = next(line for line in lines if line.startswith("| Model"))
    assert head.split(" | ")[2:] == ["swap", "Δ swap (paired, pp)", "light", "Δ light (paired, pp) |"]
    rows = [line for line in lines if line.startswith("| **")]
    assert [r.split(" | ")[0] for r in rows] == ["| **LaDA** (ours)", "| **CLIP-RT\\*** (ours)", "| **Scripted expert**"]
    assert "measured · default (small-scale) · abc1234 · 2026-12-17" in rows[0]
    assert "20.0 (" in rows[0] and "-30.0 [-40.0, +10.0] (n=20)" in rows[0]      # 4/20, drop 5·(4−10)
    assert rows[2].count("95.0 (") == 2                                         # the experts' 19/20, per family
    assert "Episodes per measured cell: 20." in md and "swap = LIBERO-PRO `swap` suites" in md
    tex = RR.render_latex(metrics, ["lada", "no_scl", "clip_rt"])
    assert tex.count("\\\\\n") == 4 and "\\label{tab:robustness}" in tex          # header + 2 variants + experts
    assert "no_scl" not in md                                                   # a variant with no summary: no row


def test_summaries_of_different_families_are_refused_and_none_is_said_plainly():
    with pytest.raises(ValueError, match="eval_robustness@clip_rt.json: perturbation families"):
        RR.render_markdown([_summary("lada", 4, 12), _summary("clip_rt", 0, 1, families=("swap", "camera"))],
                           ["lada", "clip_rt"])
    md = RR.render_markdown([], ["lada"])
    assert "not measured" in md and md.startswith("### Table R")
    assert "\\begin{tabular}" in RR.render_latex([], ["lada"])


@pytest.mark.slow
def test_the_stage_pairs_a_perturbed_evaluation_with_the_unperturbed_one_and_tables_shows_it(tmp_path, monkeypatch):
    """`lada eval` then `lada eval_robustness` on a tiny checkpoint (two 8-step episodes of
    LIBERO-Goal task 1 per family: its LIBERO-PRO swap suite and the light family), the experts on
    the same episodes, then `lada tables`: the summary's format is what the table reads."""
    import json
    import sys
    from pathlib import Path

    from typer.testing import CliRunner

    from pipeline.cli import app
    sys.path.insert(0, str(Path(__file__).parent))
    from train_fixtures import tiny_l1_checkpoint

    ck = str(tiny_l1_checkpoint(tmp_path / "ft"))
    (tmp_path / "params.yaml").write_text(
        "profile: test (tiny)\nvariants: [lada]\n"
        "eval: {libero: {suites: [libero_goal], tasks: {libero_goal: [1]}, trials: 2, workers: 1,\n"
        "                protocol: {max_steps: 8, num_wait_steps: 2}}}\n"
        "robustness: {trials: 2, families: {swap: {pro: swap}, light: {perturb: 'light:0.5'}}}\n")
    monkeypatch.chdir(tmp_path)
    for k in ("LADA_ROOT", "LADA_PARENT_RUN_ID"):
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    r = CliRunner().invoke(app, ["eval", "--benchmark", "libero", "--checkpoint", ck, "--variant", "lada",
                                 "--out", "evals/libero/lada"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    r = CliRunner().invoke(app, ["eval_robustness", "--variant", "lada", "--checkpoint", ck, "--out", "evals/robustness"])
    assert r.exit_code != 0 and "experts_robustness" in r.output        # the shared experts come first
    r = CliRunner().invoke(app, ["experts_robustness"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    r = CliRunner().invoke(app, ["eval_robustness", "--variant", "lada", "--checkpoint", ck, "--out", "evals/robustness"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    experts = json.loads((tmp_path / "reports/metrics/experts_robustness.json").read_text())
    m = json.loads((tmp_path / "reports/metrics/eval_robustness@lada.json").read_text())
    assert m["benchmark"] == "robustness" and m["profile"] == "test (tiny)" and m["family_order"] == ["swap", "light"]
    swap, light = m["families"]["swap"], m["families"]["light"]
    assert swap["suites"] == ["libero_goal_swap"] and light["suites"] == ["libero_goal"]
    assert sorted(swap["episodes"]) == ["libero_goal_swap/1/0", "libero_goal_swap/1/1"]
    for b in (swap, light):
        assert b["overall"]["episodes"] == 2 and b["unperturbed"]["episodes"] == 2 and b["drop"]["episodes"] == 2
        assert sorted(b["expert"]["outcomes"]) == ["libero_goal/1/0", "libero_goal/1/1"]
    assert light["expert"]["successes"] == 2                       # the experts solve task 1 (docs/experts.md)
    assert {f: b["expert"] for f, b in m["families"].items()} == {f: b["expert"] for f, b in experts["families"].items()}
    assert (tmp_path / "evals/robustness/lada/light/episodes.parquet").is_file()
    r = CliRunner().invoke(app, ["tables"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    md = (tmp_path / "reports/tables/robustness.md").read_text()
    row = next(ln for ln in md.splitlines() if ln.startswith("| **LaDA** (ours)"))
    assert "measured · test (tiny) · " in row and row.count("(n=2)") == 2
    assert "| **Scripted expert** |" in md


def test_twin_families_name_a_twin_suite_or_a_visual_family_and_pair_with_the_nominal_episodes():
    got = S.parse_families({"object_pose": {"suite": "CubeInBox_pose"}, "lighting": {"perturb": "light:0.5"}},
                           S.TWIN_FAMILY_KINDS, "twin.families")
    assert S.family_suites(got["object_pose"], ["CubeInBox"]) == ["CubeInBox_pose"]
    assert S.family_suites(got["lighting"], ["CubeInBox"]) == ["CubeInBox"]
    for bad, words in [({"x": {"suite": "Stack_D0"}}, ["twin.families.x", "CubeInBox_box"]),
                       ({"x": {"pro": "swap"}}, ["twin.families.x", "exactly one of ('suite', 'perturb')"])]:
        with pytest.raises(ValueError) as e:
            S.parse_families(bad, S.TWIN_FAMILY_KINDS, "twin.families")
        assert all(w in str(e.value) for w in words), (bad, str(e.value))
    with pytest.raises(ValueError, match="robustness.families.x"):
        S.parse_families({"x": {"suite": "CubeInBox_pose"}})          # LIBERO's families take no twin suite
    nominal = {f"CubeInBox/0/{i}": 1 for i in range(4)}
    b = S.paired_block({f"CubeInBox_pose/0/{i}": int(i < 2) for i in range(4)}, nominal, "twin",
                       base=lambda k: f"CubeInBox/{k.split('/', 1)[1]}")
    assert b["drop"]["diff"] == pytest.approx(-50.0) and b["unperturbed"]["successes"] == 4


def test_the_twin_table_has_a_nominal_column_and_follows_table_r():
    def twin(variant):
        m = _summary(variant, 14, 9)
        m["families"] = {"object_pose": {**m["families"]["swap"], "spec": {"suite": "CubeInBox_pose"}},
                         "lighting": {**m["families"]["light"], "spec": {"perturb": "light:0.5"}}}
        m.update(benchmark="twin", family_order=["object_pose", "lighting"], _file=f"eval_twin@{variant}.json",
                 nominal={"episodes": 20, "successes": 16, "success_rate": 0.8, "ci95": [0.58, 0.92]})
        return m

    md = RR.render_markdown([twin("lada")], ["lada"], RR.TWIN)
    head = next(line for line in md.splitlines() if line.startswith("| Model"))
    assert head.split(" | ")[2:5] == ["nominal", "object_pose", "Δ object_pose (paired, pp)"]
    row = next(line for line in md.splitlines() if line.startswith("| **LaDA**"))
    assert row.split(" | ")[2].startswith("80.0 (") and "scene `CubeInBox_pose`" in md and "init index" in md
    expert = next(line for line in md.splitlines() if line.startswith("| **Scripted expert**"))
    assert expert.count("95.0 (") == 3                                # nominal (the visual family's) + 2 families
    tex = RR.render_latex([twin("lada")], ["lada"], RR.TWIN)
    assert "\\label{tab:twin}" in tex and tex.count("\\\\\n") == 3
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        (md_path, tex_path) = RR.write_robustness([_summary("lada", 4, 12), twin("lada")], d, ["lada"])
        text = md_path.read_text()
        assert text.index("### Table R ") < text.index("### Table R2") and tex_path.read_text().count("\\begin{table}") == 2
        (md_path, _) = RR.write_robustness([_summary("lada", 4, 12)], d, ["lada"])
        assert "Table R2" not in md_path.read_text()                 # no twin summary: Table R alone


def test_experts_measured_on_other_episodes_are_refused_naming_the_file(tmp_path):
    from pipeline.stages.robustness import parse_families, read_experts

    fams = parse_families({"swap": {"pro": "swap"}, "light": {"perturb": "light:0.5"}})
    block = {"episodes": 2, "successes": 2, "success_rate": 1.0, "ci95": [0.34, 1.0],
             "outcomes": {"libero_goal/1/0": 1, "libero_goal/1/1": 1}}
    doc = {"suites": ["libero_goal"], "tasks": {"libero_goal": [1]}, "trials_per_task": 2,
           "families": {n: {"spec": dict(f), "suites": [], "expert": block} for n, f in fams.items()}}
    path = tmp_path / "experts_robustness.json"
    with pytest.raises(ValueError, match="experts not found: .*experts_robustness.json"):
        read_experts(path, fams, ["libero_goal"], {"libero_goal": [1]}, 2)
    path.write_text(json.dumps(doc))
    assert read_experts(path, fams, ["libero_goal"], {"libero_goal": [1]}, 2) == {"swap": block, "light": block}
    with pytest.raises(ValueError, match=r"experts_robustness.json: trials_per_task 2, but params give 3"):
        read_experts(path, fams, ["libero_goal"], {"libero_goal": [1]}, 3)
    with pytest.raises(ValueError, match=r"experts_robustness.json: tasks"):
        read_experts(path, fams, ["libero_goal"], {"libero_goal": [0, 1]}, 2)
    other = parse_families({"swap": {"pro": "swap"}, "light": {"perturb": "light:0.8"}})
    with pytest.raises(ValueError, match=r"family light .* not measured"):
        read_experts(path, other, ["libero_goal"], {"libero_goal": [1]}, 2)
