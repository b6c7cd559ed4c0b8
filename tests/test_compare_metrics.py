"""scripts/compare_metrics.py, the reproducibility contract's same-machine check."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).parents[1] / "scripts" / "compare_metrics.py"


def _write(d: Path, name: str, body: dict) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_text(json.dumps(body))


def _run(a: Path, b: Path, *only: str) -> subprocess.CompletedProcess:
    args = [sys.executable, str(SCRIPT), str(a), str(b)] + (["--only", *only] if only else [])
    return subprocess.run(args, capture_output=True, text=True, timeout=60)


def test_wall_clock_and_host_differ_numbers_do_not(tmp_path):
    base = {"overall": {"successes": 16, "episodes": 84}, "failure_reasons": {"timeout": 68},
            "seconds": 12.5, "train": {"samples_per_s": 1800.0}, "date": "2026-12-24", "host": {"cpu_model": "A"}}
    _write(tmp_path / "a", "eval_libero@lada.json", base)
    _write(tmp_path / "b", "eval_libero@lada.json", {**base, "seconds": 99.0, "train": {"samples_per_s": 3.0},
                                                      "date": "2027-01-01", "host": {"cpu_model": "B"}})
    r = _run(tmp_path / "a", tmp_path / "b")
    assert r.returncode == 0 and "1/1 metrics files identical" in r.stdout, r.stdout
    _write(tmp_path / "b", "eval_libero@lada.json", {**base, "failure_reasons": {"timeout": 67}})
    r = _run(tmp_path / "a", tmp_path / "b")
    assert r.returncode == 1 and "failure_reasons.timeout: 68 != 67" in r.stdout, r.stdout


def test_a_file_missing_on_one_side_fails_and_only_selects(tmp_path):
    _write(tmp_path / "a", "pretrain@lada.json", {"x": 1})
    _write(tmp_path / "a", "eval_libero@lada.json", {"x": 1})
    _write(tmp_path / "b", "eval_libero@lada.json", {"x": 1})
    assert _run(tmp_path / "a", tmp_path / "b").returncode == 1
    assert _run(tmp_path / "a", tmp_path / "b", "eval_libero@*").returncode == 0
