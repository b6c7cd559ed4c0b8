"""`lada features`: the frozen image trunk's features of every frame of one dataset (the feature
cache that pretraining and fine-tuning read, lada.data.features). Orchestration only."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def features(
    frames: Path = typer.Option(..., help="frames directory written by `lada ingest` (data/frames/<dataset>)"),
    out: Path = typer.Option(..., help="cache directory (data/features/<dataset>)"),
    params: Path = typer.Option(Path("params.yaml"), help="params file (its `model` section names the towers)"),
    metrics: Optional[Path] = typer.Option(None, help="metrics JSON (default reports/metrics/features@<name>.json)"),
    batch_size: int = typer.Option(8, help="frames per trunk forward"),
    threads: int = typer.Option(1, help="torch threads (the scheduler runs one stage a core)"),
) -> None:
    """Cache the image trunk's features of one dataset's frames (needs model.freeze: towers)."""
    import torch

    from lada.data.features import compute_features
    from lada.model import LadaModel, ModelConfig
    from pipeline import tracking
    from pipeline.params import load_params
    from pipeline.progress import Reporter

    if not params.is_file():
        raise typer.BadParameter(f"params file not found: {params}")
    p = load_params(params)
    try:
        mcfg = ModelConfig.from_params(p.get("model") or {})
    except ValueError as e:
        typer.echo(f"{params}: model: {e}", err=True)
        raise typer.Exit(code=2) from e
    if mcfg.freeze != "towers":
        # a profile that trains its towers (the paper's) has nothing to cache: the stage keeps the
        # DAG's shape and writes only what says so (no feature file, so no training can read one)
        from lada.fileio import atomic_write_json
        atomic_write_json(out / "meta.json", {"cached": False, "reason": f"model.freeze is {mcfg.freeze!r}"},
                          indent=None, sort_keys=False)
        from pipeline.outputs import write_metrics
        write_metrics(metrics or Path("reports/metrics") / f"features@{out.name}.json", {"cached": 0})
        typer.echo(f"{out.name}: nothing cached (model.freeze {mcfg.freeze!r}: the towers train end to end)")
        return
    if threads > 0:
        torch.set_num_threads(threads)
    name = out.name
    metrics = metrics or Path("reports/metrics") / f"features@{name}.json"
    model = LadaModel(mcfg)
    try:
        with tracking.stage_run("features", name, p, keys=["model"]) as tr, \
                Reporter(f"features {name}", unit="frames") as bar:
            done = [0]

            def progress(n: int) -> None:
                bar.advance(n - done[0])
                done[0] = n

            meta = compute_features(frames, model, out, batch_size=batch_size, progress=progress)
            result = {k: meta[k] for k in ("frames", "distinct_frames", "feature_dim", "image_size", "seconds")}
            result["frames_per_s"] = round(meta["distinct_frames"] / max(meta["seconds"], 1e-9), 1)
            if meta.get("wrist_frames"):          # frames rendered with the wrist camera (`lada demos --wrist`)
                result["wrist_frames"] = meta["wrist_frames"]
            tr.log_metrics_json(metrics, result)
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"features failed: {e}", err=True)
        raise typer.Exit(code=2) from e
    typer.echo(f"{name}: {meta['distinct_frames']} distinct of {meta['frames']} frames, "
               f"F = {meta['feature_dim']}, {meta['seconds']} s -> {out}")


COMMANDS = {"features": features}
