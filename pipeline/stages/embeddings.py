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
    frames: Optional[list[Path]] = typer.Option(None, help="labelled frames directories (repeatable; default: "
                                                         "params embeddings.datasets, found in pretrain.sources)"),
    out: Path = typer.Option(Path("reports/figures/tsne.png"), help="figure path"),
    metrics: Path = typer.Option(Path("reports/metrics/embeddings.json"), help="metrics JSON"),
    limit: int = typer.Option(600, help="held-out frames to embed"),
    seed: int = typer.Option(0, help="t-SNE and untrained-model seed"),
    params: Path = typer.Option(Path("params.yaml"), help="params file (pretrain.heldout_fraction, embeddings)"),
) -> None:
    """t-SNE of action embeddings with and without LaDA (paper's t-SNE figure)."""
    from lada.embeddings import embed_with_and_without, plot_tsne
    from pipeline import tracking
    from pipeline.params import load_params

    p = load_params(params)
    pre = p.get("pretrain") or {}
    if "heldout_fraction" not in pre:
        raise typer.BadParameter(f"{params}: pretrain.heldout_fraction is not set (the split the t-SNE reads)")
    heldout = float(pre["heldout_fraction"])
    if not frames:
        names = list((p.get("embeddings") or {}).get("datasets") or [])
        sources = pre.get("sources") or {}
        missing = [n for n in names if n not in sources]
        if not names or missing:
            raise typer.BadParameter(f"{params}: embeddings.datasets {names} must name pretrain.sources keys "
                                     f"({sorted(sources)}); missing {missing}")
        frames = [Path(sources[n]) for n in names]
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
