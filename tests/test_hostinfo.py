"""Every metrics file says what its numbers ran on (issue 43): CPU, BLAS kernel, torch, MuJoCo."""

from __future__ import annotations

import json


def test_metrics_file_records_the_host(tmp_path):
    import numpy  # noqa: F401  - loads the BLAS threadpoolctl reports

    from pipeline.outputs import write_metrics
    p = write_metrics(tmp_path / "m.json", {"success": 0.5})
    m = json.loads(p.read_text())
    assert m["success"] == 0.5
    h = m["host"]
    assert h["cores"] >= 1 and h["machine"]
    assert isinstance(h["torch"]["cpu_capability"], str) and h["torch"]["cpu_capability"]
    assert h["packages"]["mujoco"] != "missing"
    assert any(lib.get("user_api") == "blas" for lib in h["blas"]), h["blas"]
    assert set(h["cpu_simd_flags"]) <= set(__import__("lada.hostinfo").hostinfo.SIMD_FLAGS)
    # a caller's own host entry (a summary merged from several machines) is kept as given
    m2 = json.loads(write_metrics(tmp_path / "n.json", {"host": "shards"}).read_text())
    assert m2["host"] == "shards"


def test_cpuinfo_is_read_where_there_is_one():
    import os

    from lada.hostinfo import _cpuinfo
    model, flags = _cpuinfo()
    if os.path.exists("/proc/cpuinfo"):
        assert flags, "no flags line read from /proc/cpuinfo"
    assert isinstance(model, str)
