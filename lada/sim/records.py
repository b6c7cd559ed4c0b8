"""Episode records of the evaluator: one small Parquet part file per finished episode, the merged
Parquet file, videos, and the per-task / per-suite summary with Wilson intervals."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from lada.sim.base import TaskSpec
from lada.stats import wilson_interval


RECORD_COLUMNS = ["suite", "task_id", "task", "init_index", "seed", "success", "steps", "seconds",
                  "failure_reason", "config"]
KEY = ("suite", "task_id", "init_index", "seed", "config")


def part_path(parts: Path, rec: dict[str, Any]) -> Path:
    return parts / f"{rec['suite']}__{rec['task_id']}__{rec['init_index']}__{rec['seed']}__{rec['config']}.parquet"


def write_records(path: Path, records: list[dict[str, Any]]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(records, schema=_schema())
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)


def _schema() -> Any:
    import pyarrow as pa

    return pa.schema([("suite", pa.string()), ("task_id", pa.int32()), ("task", pa.string()),
                      ("init_index", pa.int32()), ("seed", pa.int32()), ("success", pa.bool_()),
                      ("steps", pa.int32()), ("seconds", pa.float64()), ("failure_reason", pa.string()),
                      ("config", pa.string())])


def read_records(out_parquet: str | Path) -> list[dict[str, Any]]:
    """All records of a (possibly interrupted) run: the merged file plus any part files, one per key."""
    import pyarrow.parquet as pq

    out = Path(out_parquet)
    recs: dict[tuple, dict[str, Any]] = {}
    files = ([out] if out.exists() else []) + sorted(Path(str(out) + ".parts").glob("*.parquet"))
    for f in files:
        try:
            rows = pq.read_table(f).to_pylist()
        except Exception as e:
            raise ValueError(f"evaluation record file {f} is unreadable: {e}") from e
        for r in rows:
            r["config"] = r.get("config") or ""       # records written before the key had a config
            recs[tuple(r[k] for k in KEY)] = r
    return list(recs.values())


def save_video(video_dir: Path, task: TaskSpec, init_index: int, frames: list[np.ndarray], success: bool) -> None:
    import imageio.v2 as imageio

    video_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{task.suite}__{task.task_id:02d}__init{init_index:02d}__{'success' if success else 'fail'}"
    tmp = video_dir / f".{stem}.tmp.mp4"
    imageio.mimwrite(tmp, frames, fps=5, macro_block_size=1)   # one frame per query (K steps)
    os.replace(tmp, video_dir / f"{stem}.mp4")
    # A PNG strip of 8 evenly spaced frames: the MLflow UI previews images, not mp4.
    idx = np.linspace(0, len(frames) - 1, num=min(8, len(frames))).round().astype(int)
    tmp = video_dir / f".{stem}.tmp.png"
    imageio.imwrite(tmp, np.concatenate([frames[i] for i in idx], axis=1), format="png")
    os.replace(tmp, video_dir / f"{stem}.png")


def summarize(records: list[dict[str, Any]], protocol: dict | None = None) -> dict[str, Any]:
    """Success rate per task and per suite with Wilson 95% intervals, plus simulator versions."""
    from lada.sim.libero import sim_versions

    def block(rs: list[dict[str, Any]]) -> dict[str, Any]:
        n, k = len(rs), sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, n)
        return {"episodes": n, "successes": k, "success_rate": k / n if n else 0.0, "ci95": [lo, hi]}

    per_task: dict[str, Any] = {}
    per_suite: dict[str, Any] = {}
    for suite in sorted({r["suite"] for r in records}):
        srs = [r for r in records if r["suite"] == suite]
        per_suite[suite] = block(srs)
        for tid in sorted({r["task_id"] for r in srs}):
            trs = [r for r in srs if r["task_id"] == tid]
            per_task[f"{suite}/{tid}"] = {"task": trs[0]["task"], **block(trs)}
    reasons: dict[str, int] = {}
    for r in records:
        if not r["success"]:
            key = r["failure_reason"].split(":")[0]
            reasons[key] = reasons.get(key, 0) + 1
    # Every episode's outcome under its pairing key: variants rolled out on the same (task, init
    # state) episodes are compared episode by episode (lada.report.paired_difference).
    episodes = {episode_key(r): int(bool(r["success"])) for r in sorted(records, key=episode_key)}
    return {"overall": block(records), "per_suite": per_suite, "per_task": per_task,
            "failure_reasons": reasons, "episodes": episodes, "protocol": protocol or {},
            "sim_versions": sim_versions()}


def episode_key(rec: dict[str, Any]) -> str:
    """``<suite>/<task_id>/<init_index>``: what makes two variants' episodes the same episode."""
    return f"{rec['suite']}/{int(rec['task_id'])}/{int(rec['init_index'])}"
