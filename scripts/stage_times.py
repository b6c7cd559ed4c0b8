"""Per-stage wall time of one `lada repro` (or every stage run in the store), from MLflow's records.

    python scripts/stage_times.py                       # the newest parent run in ./mlflow.db
    python scripts/stage_times.py --uri sqlite:///clone/mlflow.db --all
    python scripts/stage_times.py --uri sqlite:///clone/mlflow.db --write reports/stage_times.json

Prints a Markdown table: stage group (the part of `<stage>@<item>` before the '@'), runs, seconds
each (min-max) and their sum, and the parent run's own duration. Reads the store only, except
with ``--write``: each chosen run's seconds merged into the stage-times file by which ``lada repro``
orders its stages (pipeline/scheduler.py; ``lada repro`` itself records the stages it runs there).
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uri", default=f"sqlite:///{Path.cwd() / 'mlflow.db'}", help="MLflow tracking URI")
    ap.add_argument("--experiment", default=None, help="experiment name (default: every experiment)")
    ap.add_argument("--all", action="store_true", help="every stage run in the store, not one parent's")
    ap.add_argument("--write", type=Path, default=None, help="merge each run's seconds into this stage-times file")
    a = ap.parse_args()
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=a.uri)
    exps = [client.get_experiment_by_name(a.experiment)] if a.experiment else client.search_experiments()
    ids = [e.experiment_id for e in exps if e is not None]
    runs = client.search_runs(ids, max_results=50000)
    parents = sorted((r for r in runs if r.data.tags.get("stage") == "parent"), key=lambda r: r.info.start_time)
    if a.all or not parents:
        chosen, parent = [r for r in runs if r.data.tags.get("stage") != "parent"], None
    else:
        parent = parents[-1]
        chosen = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == parent.info.run_id]
    groups: dict[str, list[float]] = defaultdict(list)
    each: dict[str, float] = {}
    for r in sorted(chosen, key=lambda r: r.info.start_time):
        if r.info.end_time:
            groups[r.info.run_name.split("@")[0]].append((r.info.end_time - r.info.start_time) / 1000)
            each[r.info.run_name] = (r.info.end_time - r.info.start_time) / 1000     # the newest run wins
    if a.write is not None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        from pipeline.scheduler import save_times
        save_times(a.write, each)
    print("| stage | runs | seconds each | sum (s) |\n|---|--:|--:|--:|")
    for name, ts in sorted(groups.items(), key=lambda kv: -sum(kv[1])):
        print(f"| `{name}` | {len(ts)} | {min(ts):.0f}-{max(ts):.0f} | {sum(ts):.0f} |")
    total = sum(sum(ts) for ts in groups.values())
    print(f"| **all stage runs** | {sum(map(len, groups.values()))} | | **{total:.0f}** |")
    if parent is not None and parent.info.end_time:
        print(f"\nparent run {parent.info.run_name} ({parent.info.run_id[:8]}, {parent.info.status}): "
              f"{(parent.info.end_time - parent.info.start_time) / 1000:.0f} s")


if __name__ == "__main__":
    main()
