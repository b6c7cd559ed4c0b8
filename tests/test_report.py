"""lada.reported (checked against the paper's LaTeX), lada.report tables/figures, and `lada tables`."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from lada import report as Rp
from lada import reported as R

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "lada.tex"


def _block(k: int, n: int) -> dict:
    lo, hi = Rp.wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n, "ci95": [float(lo), float(hi)]}


def _libero(variant: str, ks: dict[str, int], n: int = 10, **meta) -> dict:
    return {"benchmark": "libero", "variant": variant, "profile": "default (small-scale)",
            "commit": "0123456789abcdef", "dirty": False, "date": "2026-12-13T10:00:00+00:00",
            "per_suite": {s: _block(k, n) for s, k in ks.items()}, **meta}


def _paper_rows(label: str) -> list[list[str]]:
    tex = PAPER.read_text()
    body = tex[tex.index(f"\\label{{{label}}}"):]
    body = body[:body.index("\\end{tabular}")]
    rows = []
    for line in body.splitlines():
        if "&" not in line or "textbf{Model}" in line or "Spatial}" in line or "C\\_D0" in line:
            continue
        line = re.sub(r"\\cite\{[^}]*\}", "", line)
        line = re.sub(r"\\(textbf|underline)\{([^}]*)\}", r"\2", line)
        line = line.replace("\\hline", "").replace("\\%", "").replace("\\\\", "").replace("$\\pi$", "π")
        cells = [c.strip() for c in line.split("&")]
        if cells[0] == "" and "Simulation" in line:
            continue
        rows.append(cells)
    return rows


@pytest.mark.skipif(not PAPER.exists(), reason="paper source not present")
@pytest.mark.parametrize("label, rows, has_params", [
    ("tab:libero_results", R.LIBERO, True), ("tab:mimicgen_results", R.MIMICGEN, False),
    ("tab:ablation_libero", R.ABLATION, False)])
def test_reported_numbers_match_the_paper_source(label, rows, has_params):
    paper = _paper_rows(label)
    assert len(paper) == len(rows)
    for cells, row in zip(paper, rows):
        name = cells[0].replace("Ours (LaDA)", "LaDA").replace("Ours", "LaDA").replace("\\_", "_")
        assert name == row.model
        nums = cells[2:] if has_params else cells[1:]
        if has_params:
            assert cells[1] == (row.params or "/")
        assert [float(x) for x in nums] == [*row.values, row.avg], row.model


def test_wilson_interval_known_values_and_matches_the_evaluator():
    lo, hi = Rp.wilson_interval(np.array([0, 5, 10, 49]), np.array([10, 10, 10, 50]))
    z2 = 1.96 ** 2       # closed forms at the edges: k=0 -> hi = z²/(n+z²); k=n -> lo = n/(n+z²)
    np.testing.assert_allclose(lo, [0.0, 0.23659, 10 / (10 + z2), 0.89504], atol=2e-5)
    np.testing.assert_allclose(hi, [z2 / (10 + z2), 0.76341, 1.0, 0.99646], atol=2e-5)
    assert (lo >= 0).all() and (hi <= 1).all()
    from lada.sim.rollout import wilson_interval
    for k, n in [(0, 10), (3, 7), (50, 50)]:
        np.testing.assert_allclose(Rp.wilson_interval(k, n), wilson_interval(k, n), atol=1e-12)


def test_tables_put_measured_rows_beside_reported_and_dash_missing():
    metrics = [_libero("lada", {"libero_spatial": 5, "libero_object": 7, "libero_goal": 3, "libero_10": 1}),
               _libero("no_aw", {"libero_spatial": 4, "libero_goal": 2})]
    tables = Rp.build_tables(metrics, variants=("lada", "no_scl", "no_aw", "clip_rt"))
    md, tex = tables["libero"]
    lines = [ln for ln in md.splitlines() if ln.startswith("|")]
    widths = {ln.count("|") - ln.count("\\|") for ln in lines}
    assert widths == {10}                                         # 9 columns (8 + the paired one) in every row
    reported = [ln for ln in lines if "| reported |" in ln]
    measured = [ln for ln in lines if "measured" in ln]
    assert len(reported) == len(R.LIBERO) and len(measured) == 4
    assert lines.index(reported[-1]) < lines.index(measured[0])   # the two blocks never interleave
    lada = next(ln for ln in measured if ln.startswith("| **LaDA**"))
    assert "50.0 (23.7–76.3)" in lada and "default (small-scale) · 0123456 · 2026-12-13" in lada
    assert "40.0 (" in lada                                        # pooled Avg: 16 of 40
    no_aw = next(ln for ln in measured if "w/o AW" in ln)
    cells = [c.strip() for c in no_aw.strip("|").split("|")]
    assert cells[4] == "—" and cells[7] == "—" and cells[-1] == "—"  # Object, Long missing -> no Avg
    assert not any(c.startswith("0.0") for c in cells)
    assert "never read it as 0" in md
    assert "CLIP-RT\\*" in md                                      # escaped for GitHub Markdown
    ab_md, _ = tables["ablation"]
    ours = [ln for ln in ab_md.splitlines() if "(ours)" in ln]
    assert [re.match(r"\| \*\*(.+?)\*\*", ln).group(1) for ln in ours] == ["w/o SCL", "w/o AW", "LaDA"]
    mg_md, _ = tables["mimicgen"]
    assert mg_md.count("measured · not run") == 4 and "| Phoenix | reported | 94 | 48 |" in mg_md
    # the default profile evaluates two variants on MimicGen: Table 2 shows those rows only
    mg2, _ = Rp.build_tables(metrics, ("lada", "no_scl", "no_aw", "clip_rt"), {"mimicgen": ("lada", "clip_rt")})["mimicgen"]
    assert mg2.count("measured · not run") == 2 and "w/o SCL" not in mg2 and "CLIP-RT\\*" in mg2
    assert Rp.build_tables(metrics, ("lada", "no_scl", "no_aw", "clip_rt"), {"mimicgen": ("lada",)})["libero"] == tables["libero"]


def _check_latex(tex: str, ncols: int) -> None:
    assert tex.count("\\begin{") == tex.count("\\end{")
    for env in re.findall(r"\\begin\{(\w+\*?)\}", tex):
        assert tex.count(f"\\begin{{{env}}}") == tex.count(f"\\end{{{env}}}"), env
    depth = 0
    for ch in tex.replace("\\{", "").replace("\\}", ""):
        depth += {"{": 1, "}": -1}.get(ch, 0)
        assert depth >= 0
    assert depth == 0
    for cmd in ("\\toprule", "\\midrule", "\\bottomrule"):
        assert cmd in tex
    spec = re.search(r"\\begin\{tabular\}\{([lcr]+)\}", tex).group(1)
    assert len(spec) == ncols
    rows = [ln for ln in tex.splitlines() if ln.endswith("\\\\")]
    assert rows and all(ln.count("&") - ln.count("\\&") == ncols - 1 for ln in rows)
    text = re.sub(r"\\label\{[^}]*\}", "", tex)          # labels may hold "_"
    assert not re.search(r"(?<!\\)[%_#&]", text.replace("\\_", "").replace("\\%", "").replace("\\#", "")
                         .replace("&", "")), "unescaped special character"


@pytest.mark.parametrize("name, ncols", [("libero", 9), ("mimicgen", 13), ("ablation", 8)])   # + the paired column
def test_latex_tables_are_well_formed_and_compile_if_pdflatex(tmp_path, name, ncols):
    metrics = [_libero("lada", {"libero_spatial": 5, "libero_goal": 3}),
               {"benchmark": "mimicgen", "variant": "clip_rt", "profile": "p_1", "commit": "abc", "dirty": True,
                "date": "2026-12-13", "per_suite": {"Stack_D0": _block(2, 4), "Coffee_D1": _block(0, 4)}}]
    _, tex = Rp.build_tables(metrics)[name]
    _check_latex(tex, ncols)
    if name == "mimicgen":
        assert "\\begin{table*}" in tex and "abc+dirty" in tex and "p\\_1" in tex
    if name == "libero":
        assert "$\\pi$-FAST" in tex
    if shutil.which("pdflatex") is None:
        return
    doc = tmp_path / "t.tex"
    doc.write_text("\\documentclass{article}\\usepackage[utf8]{inputenc}\\usepackage{booktabs}\n"
                   "\\begin{document}\n" + tex + "\\end{document}\n")
    r = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-3000:]


def test_bad_metrics_block_names_the_file(tmp_path):
    (tmp_path / "eval_libero@lada.json").write_text(json.dumps(
        {"benchmark": "libero", "variant": "lada", "per_suite": {"libero_goal": {"success_rate": 0.5}}}))
    (tmp_path / "pretrain.json").write_text(json.dumps({"loss": 1.0}))     # not an eval summary: skipped
    metrics = Rp.load_metrics(tmp_path)
    assert len(metrics) == 1
    with pytest.raises(ValueError, match=r"eval_libero@lada.json:libero_goal"):
        Rp.build_tables(metrics)
    (tmp_path / "broken.json").write_text("{")
    with pytest.raises(ValueError, match="broken.json is not valid JSON"):
        Rp.load_metrics(tmp_path)


def test_figures_and_curves(tmp_path):
    gen = {"benchmark": "generalization", "variant": "lada",
           "settings": {"cross_task": {str(r): _block(i, 10) for i, r in enumerate(R.GENERALIZATION_RATIOS)}}}
    mt = {"benchmark": "mimicgen_multitask", "variant": "clip_rt",
          "modes": {"single": {"Stack": _block(3, 5)}, "multi": {"Stack": _block(4, 5), "Threading": _block(0, 5)}}}
    from lada.report_generalization import plot_generalization
    for p in (plot_generalization([gen], tmp_path / "g.png"), Rp.plot_mimicgen_multitask([mt], tmp_path / "m.png"),
              plot_generalization([], tmp_path / "empty.png")):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (tmp_path / "c.csv").write_text("step,loss,w_il\n0,1.5,0.5\n10,1.0,\n20,0.5,0.25\n")
    c = Rp.read_curve(tmp_path / "c.csv")
    np.testing.assert_array_equal(c["step"], [0, 10, 20])
    assert np.isnan(c["w_il"][1]) and c["loss"][2] == 0.5
    assert Rp.plot_curves({"pretrain@lada": c}, tmp_path / "curves.png").stat().st_size > 1000
    (tmp_path / "bad.csv").write_text("epoch,loss\n0,1\n")
    with pytest.raises(ValueError, match="bad.csv must start with a header"):
        Rp.read_curve(tmp_path / "bad.csv")
    pts = np.random.default_rng(0).normal(size=(60, 2))
    assert Rp.plot_tsne(pts, np.repeat(["a", "b", "c"], 20), tmp_path / "tsne.png").exists()
    with pytest.raises(ValueError, match="points must be"):
        Rp.plot_tsne(pts[:, :1], np.zeros(60), tmp_path / "x.png")


def test_lada_tables_cli_writes_every_output_and_logs_them(tmp_path, monkeypatch):
    from typer.testing import CliRunner
    from pipeline.cli import app
    metrics_dir = tmp_path / "reports" / "metrics"
    metrics_dir.mkdir(parents=True)
    (metrics_dir / "eval_libero@lada.json").write_text(json.dumps(_libero("lada", {"libero_goal": 6})))
    curves = tmp_path / "reports" / "curves"
    curves.mkdir()
    (curves / "pretrain@lada.csv").write_text("step,loss\n0,1\n1,0.5\n")
    (tmp_path / "params.yaml").write_text("variants: [lada, clip_rt]\nprofile: default (small-scale)\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LADA_ROOT", raising=False)
    monkeypatch.delenv("LADA_PARENT_RUN_ID", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    r = CliRunner().invoke(app, ["tables", "--metrics-dir", str(metrics_dir), "--curves-dir", str(curves),
                                 "--out", str(tmp_path / "reports")])
    assert r.exit_code == 0, r.output + repr(r.exception)
    for rel in ["tables/libero.md", "tables/libero.tex", "tables/mimicgen.md", "tables/mimicgen.tex",
                "tables/ablation.md", "tables/ablation.tex", "tables/robustness.md", "tables/robustness.tex",
                "tables/generalization.md", "tables/pretraining.md", "figures/generalization.png",
                "figures/mimicgen_multitask.png", "figures/curves_pretrain.png", "figures/libero_seeds.png"]:
        assert (tmp_path / "reports" / rel).stat().st_size > 0, rel
    md = (tmp_path / "reports/tables/libero.md").read_text()
    assert re.findall(r"^\| \*\*(.+?)\*\* \(ours\)", md, re.M) == ["LaDA", "CLIP-RT\\*"]
    import sqlite3
    with sqlite3.connect(tmp_path / "mlflow.db") as db:
        (run_id, name), = db.execute("select run_uuid, name from runs").fetchall()
    assert name == "tables"
    arts = sorted(p.name for p in (tmp_path / "mlartifacts").glob(f"{run_id}/artifacts/*/*"))
    assert "libero.tex" in arts and "robustness.md" in arts and "generalization.png" in arts and "pretraining.md" in arts and len(arts) == 14


@pytest.mark.slow
def test_eval_stage_summary_feeds_the_tables(tmp_path, monkeypatch):
    """`lada eval` on a real (tiny) checkpoint and one short MimicGen rollout, then `lada tables`:
    the evaluator's summary format is what the report reads."""
    import sys
    from typer.testing import CliRunner
    from pipeline.cli import app
    sys.path.insert(0, str(Path(__file__).parent))
    from train_fixtures import tiny_l1_checkpoint

    tiny_l1_checkpoint(tmp_path / "ft")
    (tmp_path / "params.yaml").write_text(
        "profile: test (tiny)\nvariants: [lada]\n"
        "eval: {mimicgen: {trials: 1, workers: 0, protocol: {max_steps: 8, num_wait_steps: 2}}}\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("LADA_ROOT", raising=False)
    monkeypatch.delenv("LADA_PARENT_RUN_ID", raising=False)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path}/mlflow.db")
    r = CliRunner().invoke(app, ["eval", "--benchmark", "mimicgen", "--checkpoint", str(tmp_path / "ft/model.pt"),
                                 "--variant", "lada", "--suites", "Stack_D0", "--out", "evals/mimicgen/lada"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    summary = json.loads((tmp_path / "reports/metrics/eval_mimicgen@lada.json").read_text())
    assert summary["benchmark"] == "mimicgen" and summary["variant"] == "lada" and summary["profile"] == "test (tiny)"
    assert summary["per_suite"]["Stack_D0"]["episodes"] == 1
    assert json.loads((tmp_path / "evals/mimicgen/lada/summary.json").read_text()) == summary
    r = CliRunner().invoke(app, ["tables"])
    assert r.exit_code == 0, r.output + repr(r.exception)
    md = (tmp_path / "reports/tables/mimicgen.md").read_text()
    row = next(ln for ln in md.splitlines() if ln.startswith("| **LaDA** (ours)"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1].startswith("measured · test (tiny) · ")
    assert cells[4] in ("0.0 (0.0–79.3)", "100.0 (20.7–100.0)")          # S_D0: one episode
    assert cells[2] == "—" and cells[-2] == "—"                           # C_D0 not run, so no Avg
    assert cells[-1] == "reference"                                        # Table 2 is paired: LaDA's row
    import sqlite3
    with sqlite3.connect(tmp_path / "mlflow.db") as db:
        names = sorted(n for (n,) in db.execute("select name from runs"))
        keys = {k for (k,) in db.execute("select distinct key from latest_metrics")}
    assert names == ["eval_mimicgen@lada", "tables"]
    assert {"per_suite.Stack_D0.success_rate", "per_suite.Stack_D0.ci95.1", "episodes_done"} <= keys


# ---------------------------------------------------------------- paired differences (issue 19)

def test_newcombe_paired_interval_reduces_to_its_parts():
    from lada.report import newcombe_paired_interval, wilson_interval
    # b = c: no difference, and the interval straddles 0 symmetrically-ish
    theta, lo, hi = newcombe_paired_interval(10, 4, 4, 2)
    assert theta == 0 and lo < 0 < hi
    # swapping who succeeds alone negates the difference and mirrors the interval
    t1, l1, h1 = newcombe_paired_interval(12, 9, 2, 21)
    t2, l2, h2 = newcombe_paired_interval(12, 2, 9, 21)
    assert t1 == pytest.approx(7 / 44) and t2 == pytest.approx(-t1)
    assert (l2, h2) == pytest.approx((-h1, -l1))
    assert l1 < t1 < h1
    # phi = 0 (independent margins): the interval is Newcombe's unpaired hybrid score interval
    a, b, c, d = 4, 4, 4, 4            # ad - bc = 0
    theta, lo, hi = newcombe_paired_interval(a, b, c, d)
    (L1, L2), (U1, U2) = wilson_interval(np.array([a + b, a + c]), np.array([16, 16]))
    p1 = p2 = 0.5
    assert lo == pytest.approx(theta - np.hypot(p1 - L1, U2 - p2))
    assert hi == pytest.approx(theta + np.hypot(U1 - p1, p2 - L2))


def test_newcombe_paired_interval_agrees_with_a_paired_bootstrap():
    """Coverage check against the obvious alternative: a percentile bootstrap over the pairs."""
    from lada.report import newcombe_paired_interval
    a, b, c, d = 30, 14, 3, 13
    pairs = np.array([(1, 1)] * a + [(1, 0)] * b + [(0, 1)] * c + [(0, 0)] * d)
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(pairs), (4000, len(pairs)))
    diffs = (pairs[idx, 0] - pairs[idx, 1]).mean(axis=1)
    blo, bhi = np.quantile(diffs, [0.025, 0.975])
    theta, lo, hi = newcombe_paired_interval(a, b, c, d)
    assert theta == pytest.approx(11 / 60)
    assert abs(lo - blo) < 0.03 and abs(hi - bhi) < 0.03


def test_tables_carry_lada_minus_row_on_the_same_episodes():
    from lada import report as Rp
    suites = Rp.R.LIBERO_SUITES

    def summary(variant, wins):
        eps = {f"{s}/0/{i}": int(i < wins[j]) for j, s in enumerate(suites) for i in range(20)}
        per = {s: {"episodes": 20, "successes": wins[j]} for j, s in enumerate(suites)}
        return {"benchmark": "libero", "variant": variant, "per_suite": per, "episodes": eps,
                "profile": "test", "commit": "abc1234", "date": "2026-12-16"}

    metrics = [summary("lada", [15, 18, 12, 10]), summary("no_scl", [5, 18, 12, 4])]
    rows = Rp.measured_rows(metrics, "libero", suites, ("lada", "no_scl"))
    ref, other = rows
    assert ref.paired is None and other.paired is not None
    assert other.paired.n == 80 and other.paired.unpaired == 0
    assert other.paired.diff == pytest.approx(100 * 16 / 80)
    assert other.paired.lo > 0                     # LaDA's wins are all on episodes no_scl lost
    md = Rp.build_tables(metrics, ("lada", "no_scl"))["ablation"][0]
    assert "LaDA − row (paired, pp)" in md and "+20.0 [" in md and "(n=80)" in md and "reference" in md
    # an episode only one side ran is left out and counted
    metrics[1]["episodes"]["libero_10/0/99"] = 1
    other = Rp.measured_rows(metrics, "libero", suites, ("lada", "no_scl"))[1]
    assert other.paired.n == 80 and other.paired.unpaired == 1


def test_a_variant_over_seeds_pools_its_episodes_with_a_seed_aware_interval_and_pairs_within_seeds(tmp_path):
    """Tables 1 and 3: three seed replicas of a variant (eval summaries with train_seed 0, 1, 2 on
    the same episodes) are one row: k/n pooled, a cluster-bootstrap interval that widens when the
    seeds disagree, each seed's Avg, and LaDA - row paired within each seed, then pooled."""
    from lada import report as Rp
    from lada.report_seeds import plot_seeds
    suites = Rp.R.LIBERO_SUITES

    def summary(variant, seed, wins):
        eps = {f"{s}/0/{i}": int(i < wins[j]) for j, s in enumerate(suites) for i in range(20)}
        per = {s: {"episodes": 20, "successes": wins[j]} for j, s in enumerate(suites)}
        return {"benchmark": "libero", "variant": variant, "train_seed": seed, "per_suite": per, "episodes": eps,
                "profile": "test", "commit": "abc1234", "date": "2026-12-25", "_file": f"{variant}-s{seed}.json"}

    lada = [summary("lada", s, w) for s, w in enumerate([[15, 18, 12, 10], [10, 12, 8, 6], [16, 17, 13, 11]])]
    agree = [summary("no_scl", s, [8, 10, 6, 4]) for s in range(3)]
    metrics = lada + agree
    ref, other = Rp.measured_rows(metrics, "libero", suites, ("lada", "no_scl"))
    assert (ref.avg.k, ref.avg.n) == (15 + 18 + 12 + 10 + 10 + 12 + 8 + 6 + 16 + 17 + 13 + 11, 240)
    assert [s for s, _ in ref.per_seed] == [0, 1, 2] and ref.per_seed[1][1].pct == pytest.approx(100 * 36 / 80)
    # the seeds disagree: the pooled interval is wider than Wilson's over the same 240 episodes
    wilson = Rp.Rate.of(ref.avg.k, ref.avg.n)
    assert ref.avg.hi - ref.avg.lo > wilson.hi - wilson.lo
    assert ref.avg.lo <= ref.avg.pct <= ref.avg.hi
    # paired within each seed: +27, +8 and +29 episodes of 80, pooled over 240
    assert other.paired.n == 240 and other.paired.diff == pytest.approx(100 * (27 + 8 + 29) / 240)
    assert [round(d, 2) for _, d in other.paired_per_seed] == [round(100 * 27 / 80, 2), 10.0, round(100 * 29 / 80, 2)]
    assert other.paired.lo > 0
    md = Rp.build_tables(metrics, ("lada", "no_scl"))["libero"][0]
    assert "Per seed (Avg)" in md and "s0 68.8 · s1 45.0 · s2 71.2" in md and "cluster bootstrap" in md
    tex = Rp.build_tables(metrics, ("lada", "no_scl"))["libero"][1]
    assert "Per seed (Avg)" in tex
    assert plot_seeds([ref, other], tmp_path / "seeds.png", "t").stat().st_size > 0
    # one variant and seed twice: an error naming both files, never a silent double count
    with pytest.raises(ValueError, match=r"lada-s1.json and lada-s1.json"):
        Rp.measured_rows(metrics + [lada[1]], "libero", suites, ("lada",))
    # seed replicas a row lacks are left out of its pairing: the seeds both sides have
    one = Rp.measured_rows(lada + agree[:1], "libero", suites, ("lada", "no_scl"))[1]
    assert one.paired.n == 80 and one.per_seed == ()


def test_curves_figure_shows_the_curves_that_matter_in_a_grid(tmp_path):
    cols = ["loss", "L_a", "L_m", "L_IL", "w_CL", "w_IL", "grad_norm", "lr", "samples_per_s",
            "heldout.contrastive.L_a.excess", "heldout.retrieval_accuracy", "heldout.retrieval_majority",
            "heldout.balanced_accuracy.translation", "heldout.samples"]
    c = {"step": np.arange(5.0), **{k: np.linspace(1, 0, 5) for k in cols}}
    panels = Rp.curve_panels({"pretrain@lada": c}, "pretrain")
    assert panels[:6] == ["loss", "L_a", "L_m", "L_IL", "w_CL", "w_IL"]
    assert "heldout.contrastive.L_a.excess" in panels and "heldout.balanced_accuracy.translation" in panels
    assert not {"grad_norm", "samples_per_s", "heldout.samples", "heldout.retrieval_majority"} & set(panels)
    assert Rp.curve_panels({"x": c}, "unknown stage") == sorted(set(cols))
    from PIL import Image
    with Image.open(Rp.plot_curves({"pretrain@lada": c}, tmp_path / "c.png", stage="pretrain")) as im:
        w, h = im.size
    assert h > 0.4 * w                                  # rows of 4 panels, not one strip of 10


def test_one_wilson_for_the_evaluator_and_the_tables():
    """The evaluator's summaries and the report's tables use the same function (lada.stats); scalars
    in, floats out; arrays in, arrays out; counts that cannot be raise."""
    import lada.report
    import lada.sim.rollout
    from lada.stats import wilson_interval
    assert lada.report.wilson_interval is wilson_interval is lada.sim.rollout.wilson_interval
    lo, hi = wilson_interval(5, 10)
    assert isinstance(lo, float) and (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)
    los, his = wilson_interval(np.array([5, 0]), np.array([10, 0]))
    assert los.shape == (2,) and (los[1], his[1]) == (0.0, 1.0)
    for k, n in ((3, 2), (-1, 4), (np.array([1, 5]), np.array([2, 4]))):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            wilson_interval(k, n)


def test_the_readme_results_are_the_committed_tables():
    """README's results block is written from reports/tables by scripts/readme_results.py: a table
    regenerated without the README (or a number typed by hand) fails here."""
    import subprocess
    import sys
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run([sys.executable, str(root / "scripts" / "readme_results.py"), "--check"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def _study_block(outcomes: list[int]) -> dict:
    eps = {f"libero_goal/5/{i}": o for i, o in enumerate(outcomes)}
    return {"episodes": len(eps), "successes": sum(outcomes), "success_rate": sum(outcomes) / len(eps),
            "outcomes": eps}


def test_generalization_table_pairs_the_variants_bar_by_bar(tmp_path):
    from lada.report_generalization import generalization_markdown, write_generalization
    ratios = [str(r) for r in R.GENERALIZATION_RATIOS]
    # LaDA succeeds on the first r // 10 of 20 episodes at ratio r, and on 15 in the control bar;
    # CLIP-RT* on none, so LaDA - CLIP-RT* over the ratios is (0 + 2 + 5 + 10) / 80 = +21.25 pp
    lada = {r: _study_block([1] * (int(r) // 10) + [0] * (20 - int(r) // 10)) for r in ratios}
    lada["control"] = _study_block([1] * 15 + [0] * 5)
    clip = {r: _study_block([0] * 20) for r in ratios}
    common = {"benchmark": "generalization", "reading": "held-out instructions never trained",
              "models": {"0": "goal_r0", "100": "libero", "control": "goal_counterpart"},
              "instructions": {"cross_task": ["push the plate to the front of the stove"]}}
    metrics = [dict(common, variant="lada", settings={"cross_task": lada}),
               dict(common, variant="clip_rt", settings={"cross_task": clip})]
    md = generalization_markdown(metrics)
    assert "Ratio, as implemented: held-out instructions never trained." in md
    assert "100 → `libero`" in md and "never trained on: “push the plate to the front of the stove”" in md
    row = next(line for line in md.splitlines() if line.startswith("| cross-task | avg over ratios |"))
    assert "17/80 = 21.2 %" in row and "0/80 = 0.0 %" in row and "+21.2 [" in row and "(n=80)" in row
    assert "| cross-task | control | 15/20 = 75.0 %" in md
    assert "| similar-task | 0 % | — | — | — |" in md          # not measured: dashes, not zeros
    assert "Reported" in md and "12.3 %" in md
    table, fig = write_generalization(metrics, tmp_path)
    assert table == tmp_path / "tables" / "generalization.md" and table.read_text() == md
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pretraining_table_gives_mean_and_spread_over_each_variants_seeds():
    from lada.report_seeds import pretraining_markdown

    def held(rot, la, extra=True):
        h = {"balanced_accuracy": {"translation": 0.2, "rotation": rot, "gripper": 0.8},
             "balanced_chance": {"translation": 0.05, "rotation": 0.1, "gripper": 0.5},
             "retrieval_accuracy": 0.3, "retrieval_majority": 0.1}
        if extra:
            h["contrastive"] = {"L_a": {"excess_ratio": la}, "L_m": {"excess_ratio": la / 2}}
        return {"heldout": h}

    runs = {"lada": {**held(0.3, 0.6), "seed": 0}, "lada-s1": held(0.5, 0.8), "clip_rt": held(0.2, 0, extra=False)}
    md = pretraining_markdown(runs, ("lada", "clip_rt"))
    lada = next(line for line in md.splitlines() if line.startswith("| LaDA |"))
    assert "| 2 |" in lada and "4.000 ± 1.414" in lada and "0.700 ± 0.141" in lada and "3.000 ± 0.000" in lada
    clip = next(line for line in md.splitlines() if line.startswith("| CLIP-RT\\* |"))
    assert "| 1 |" in clip and "2.000" in clip and "—" in clip        # CLIP-RT* has no L_a, L_m
    assert "LaDA, rotation bal. acc. / chance: s0 3.000, s1 5.000" in md


def test_a_seeded_interval_never_collapses_below_the_episodes_only_one():
    """0/63 over three seeds: every bootstrap replicate is 0, so its interval is a point; the
    reported one keeps at least Wilson's over the 63 episodes (and the paired column Newcombe's)."""
    from lada import report as Rp
    suites = Rp.R.LIBERO_SUITES

    def summary(variant, seed, win):
        eps = {f"{s}/0/{i}": int(win and i == 0) for s in suites for i in range(5)}
        return {"benchmark": "libero", "variant": variant, "train_seed": seed, "episodes": eps,
                "per_suite": {s: {"episodes": 5, "successes": int(win)} for s in suites}}

    rows = Rp.measured_rows([summary("lada", s, False) for s in range(3)] + [summary("no_scl", s, False) for s in range(3)],
                            "libero", suites, ("lada", "no_scl"))
    wilson = Rp.Rate.of(0, 60)
    assert rows[0].avg.pct == 0.0 and rows[0].avg.hi == pytest.approx(wilson.hi) and wilson.hi > 5
    assert rows[1].paired.diff == 0.0 and rows[1].paired.lo < -4 and rows[1].paired.hi > 4
