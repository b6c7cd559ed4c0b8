"""Check that a finished `dvc repro` wrote well-formed reports: every metrics JSON, curve CSV, table
and figure that dvc.yaml declares exists and parses, and every measured table row names this
profile. Exit 1 with one line per problem (``python scripts/check_reports.py [ROOT]``).

Used by ``scripts/smoke_repro.sh`` (CI runs the whole DAG on the smoke profile, then applies that
experiment to its scratch clone and checks it), and by hand after a real run. It checks form, never
values: a 0 % cell is well formed, and so is a "—" (not measured) cell.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from pathlib import Path

import yaml

ROOT_DEFAULT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
TABLES = ("libero", "mimicgen", "ablation")


def _finite_numbers(x: object, where: str, problems: list[str]) -> None:
    if isinstance(x, dict):
        for k, v in x.items():
            _finite_numbers(v, f"{where}.{k}", problems)
    elif isinstance(x, list):
        for i, v in enumerate(x):
            _finite_numbers(v, f"{where}[{i}]", problems)
    elif isinstance(x, float) and not math.isfinite(x):
        problems.append(f"{where}: non-finite number {x}")


def _check_metrics(path: Path, problems: list[str]) -> None:
    try:
        m = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        problems.append(f"{path}: not JSON ({e})")
        return
    if not isinstance(m, dict) or not m:
        problems.append(f"{path}: expected a non-empty JSON object")
        return
    _finite_numbers(m, path.name, problems)
    if path.name.startswith(("eval_libero@", "eval_mimicgen@")):
        overall = m.get("overall") or {}
        n, k = overall.get("episodes"), overall.get("successes")
        if not isinstance(n, int) or n < 1 or not isinstance(k, int) or not 0 <= k <= n:
            problems.append(f"{path}: overall needs 0 <= successes <= episodes >= 1, got {overall}")
        episodes = m.get("episodes")
        if not isinstance(episodes, dict) or len(episodes) != n or set(episodes.values()) - {0, 1}:
            problems.append(f"{path}: 'episodes' must map each of the {n} episodes to 0 or 1")


def _check_curve(path: Path, problems: list[str]) -> None:
    try:
        rows = list(csv.reader(path.read_text().splitlines()))
    except OSError as e:
        problems.append(f"{path}: unreadable ({e})")
        return
    if len(rows) < 2 or rows[0][:1] != ["step"]:
        problems.append(f"{path}: expected a 'step,...' header and at least one row")
        return
    width = len(rows[0])
    for i, r in enumerate(rows[1:], 2):
        if len(r) != width:
            problems.append(f"{path}:{i}: {len(r)} fields, header has {width}")
            return
        try:
            float(r[0])
        except ValueError:
            problems.append(f"{path}:{i}: step {r[0]!r} is not a number")
            return


def _check_table(path: Path, profile: str, problems: list[str]) -> None:
    text = path.read_text() if path.is_file() else ""
    if not text.startswith("### Table"):
        problems.append(f"{path}: missing, or no '### Table' title")
        return
    ours = [line for line in text.splitlines() if "(ours)" in line]
    if not ours:
        problems.append(f"{path}: no measured '(ours)' row")
    elif not any(f"measured · {profile} ·" in line for line in ours):
        problems.append(f"{path}: no '(ours)' row is measured under the profile {profile!r} (all not measured)")
    for line in ours:
        if f"measured · {profile} ·" not in line and "—" not in line:
            problems.append(f"{path}: a measured row does not name the profile {profile!r}: {line[:80]}")
        if "nan" in line.lower():
            problems.append(f"{path}: NaN in a measured row: {line[:80]}")
    tex = path.with_suffix(".tex")
    if not tex.is_file() or "\\begin{tabular}" not in tex.read_text():
        problems.append(f"{tex}: missing, or no tabular")


def check(root: Path) -> list[str]:
    sys.path.insert(0, str(root))
    from pipeline.dvcfile import load_stages

    params = yaml.safe_load((root / "params.yaml").read_text())
    stages = load_stages(root / "dvc.yaml", params)
    problems: list[str] = []
    for name, st in sorted(stages.items()):
        for out in st.outs:
            p = root / st.wdir / out.path
            if not p.exists():
                problems.append(f"stage {name}: declared output {out.path} is missing")
            elif p.suffix == ".json" and out.path.startswith("reports/metrics/"):
                _check_metrics(p, problems)
            elif p.suffix == ".csv" and out.path.startswith("reports/curves/"):
                _check_curve(p, problems)
            elif p.suffix == ".png" and p.read_bytes()[:8] != PNG:
                problems.append(f"{p}: not a PNG")
    # the robustness table where the DAG has its stage (a run of an older dvc.yaml has none)
    robust = ("robustness",) if any(n.startswith("eval_robustness@") for n in stages) else ()
    for t in TABLES + robust:
        _check_table(root / "reports" / "tables" / f"{t}.md", str(params.get("profile")), problems)
    if any(n.startswith("eval_twin@") for n in stages):          # Table R2 under Table R, same file
        text = (root / "reports" / "tables" / "robustness.md")
        text = text.read_text() if text.is_file() else ""
        twin = text[text.find("### Table R2"):] if "### Table R2" in text else ""
        if not any(f"measured · {params.get('profile')} ·" in line for line in twin.splitlines() if "(ours)" in line):
            problems.append(f"{root / 'reports/tables/robustness.md'}: no Table R2 row measured under the profile "
                            f"{params.get('profile')!r} (the DAG has eval_twin stages)")
    for fig in sorted((root / "reports" / "figures").glob("*.png")):
        if fig.read_bytes()[:8] != PNG or fig.stat().st_size < 1024:
            problems.append(f"{fig}: not a PNG of at least 1 KiB")
    return problems


def main(argv: list[str]) -> int:
    root = Path(argv[1]).resolve() if len(argv) > 1 else ROOT_DEFAULT
    problems = check(root)
    for p in problems:
        print(p)
    n = len(list((root / "reports").rglob("*.*")))
    print(f"check_reports: {n} report files under {root / 'reports'}, {len(problems)} problem(s)")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
