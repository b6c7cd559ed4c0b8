"""`lada embeddings`: t-SNE of action embeddings of held-out frames, without LaDA pretraining
(the same network, untrained, same seed) and with it; writes the figure and silhouette scores."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer


def embeddings(
    checkpoint: Path = typer.Option(Path("models/pretrain/lada/model.pt"), help="pretrained LaDA checkpoint"),
    frames: list[Path] = typer.Option(..., help="labelled frames directories (repeatable)"),
    out: Path = typer.Option(Path("reports/figures/tsne.png"), help="figure path"),
    metrics: Path = typer.Option(Path("reports/metrics/embeddings.json"), help="metrics JSON"),
    limit: int = typer.Option(600, help="held-out frames to embed"),
    seed: int = typer.Option(0, help="t-SNE and untrained-model seed"),
    params: Optional[Path] = typer.Option(Path("params.yaml"), help="params file (heldout_fraction)"),
) -> None:
    """t-SNE of action embeddings with and without LaDA (paper's t-SNE figure)."""
    import yaml

    from lada.embeddings import embed_with_and_without, plot_tsne
    from pipeline import tracking

    p = yaml.safe_load(params.read_text()) if params and params.is_file() else {}
    heldout = float((p.get("pretrain") or {}).get("heldout_fraction", 0.1))
    run_params = {"pretrain": {"heldout_fraction": heldout}, "embeddings": {"limit": limit, "seed": seed,
                  "checkpoint": str(checkpoint), "frames": [str(f) for f in frames]}}
    with tracking.stage_run("embeddings", None, run_params) as run:
        without, with_lada = embed_with_and_without(str(checkpoint), {f.name: str(f) for f in frames}, heldout,
                                                    limit, seed)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
        scores = plot_tsne(without, with_lada, str(tmp), seed)
        os.replace(tmp, out)
        result = {"n_frames": int(len(with_lada["A"])), **scores}
        run.log_metrics_json(metrics, result)
        run.log_artifact(out, "figures")
    typer.echo(json.dumps(result))


COMMANDS = {"embeddings": embeddings}
