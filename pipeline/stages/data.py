"""Data stages: `lada ingest` (RLDS -> Parquet frames) and `lada label` (primitive columns)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def _params_section(name: str) -> dict:
    """The ``name`` section of params.yaml (+ overlay); empty when there is no params file."""
    from pipeline.params import load_params

    try:
        return dict(load_params().get(name) or {})
    except FileNotFoundError:
        return {}


def ingest(
    source: Path = typer.Option(..., help="TFDS version directory <root>/<dataset>/<version>"),
    dataset: str = typer.Option(..., help="registry entry name (see lada/data/oxe_registry.yaml)"),
    out: Path = typer.Option(..., help="output frames directory"),
    entry: Optional[Path] = typer.Option(None, help="custom entry YAML (same fields as a registry entry)"),
    name: Optional[str] = typer.Option(None, help="value of the `dataset` column (default: the entry name)"),
    image_size: Optional[int] = typer.Option(None, help="square resize (default: params ingest.image_size, else keep)"),
    max_episodes: Optional[int] = typer.Option(None, help="stop after this many source records"),
) -> None:
    """Ingest one RLDS/TFDS dataset into FRAMES_SCHEMA Parquet with a manifest and a quarantine."""
    from lada.data.ingest import IngestConfig, ingest as run
    from lada.data.oxe import get_entry, load_entry
    from lada.data.rlds import RldsError

    from pipeline import tracking
    from pipeline.params import load_params

    params = _params_section("ingest")
    if image_size is not None:
        params["image_size"] = image_size
    if max_episodes is not None:
        params["max_episodes"] = max_episodes
    try:
        cfg = IngestConfig.from_params(params)
        spec = load_entry(entry) if entry is not None else get_entry(dataset)
        if entry is not None and spec.name != dataset:
            spec = type(spec).from_dict(dataset, {**spec.__dict__, "name": dataset})
        from pipeline.progress import Reporter
        with tracking.stage_run("ingest", name or dataset, {"ingest": params, "entry": spec.name}) as tr, \
                Reporter(f"ingest {name or dataset}", unit="episodes") as bar:
            manifest = run(source, spec, out, dataset=name, cfg=cfg, progress=lambda frames: bar.advance())
            tr.log_metrics({k: manifest[k] for k in ("episodes_in", "episodes_written",
                                                      "episodes_quarantined", "frames_written")})
    except (RldsError, KeyError, ValueError, FileNotFoundError) as e:
        typer.echo(f"ingest failed: {e}", err=True)
        raise typer.Exit(code=2) from e
    typer.echo(f"{manifest['dataset']}: {manifest['episodes_written']}/{manifest['episodes_in']} episodes, "
               f"{manifest['frames_written']} frames written, {manifest['episodes_quarantined']} "
               f"quarantined -> {out}")


def label(
    frames: Optional[list[Path]] = typer.Option(None, help="frames directories written by `lada ingest` (repeatable)"),
    frames_root: Optional[Path] = typer.Option(None, help="label every frames directory under this folder"),
    out: Path = typer.Option(..., help="parent directory: each input is labelled into <out>/<input name>"),
    no_figure: bool = typer.Option(False, "--no-figure", help="skip the PNG histograms"),
) -> None:
    """Add translation/rotation/gripper ids and descriptions (params section `primitives`)."""
    from lada.data.label import check_frames, label_frames
    from lada.primitives import PrimitiveSpec
    from pipeline import tracking

    frames = list(frames or [])
    if frames_root is not None:
        if not frames_root.is_dir():
            raise typer.BadParameter(f"--frames-root {frames_root} is not a directory")
        frames += sorted(d for d in frames_root.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not frames:
        raise typer.BadParameter("give --frames DIR (repeatable) or --frames-root DIR")
    names = [f.name for f in frames]
    if len(set(names)) != len(names):
        raise typer.BadParameter(f"frames directories must have distinct names, got {names}")
    try:
        for f in frames:                  # every input checked before any output is written
            check_frames(f)
        spec = PrimitiveSpec.from_params(_params_section("primitives"))
        from pipeline.progress import Reporter
        with tracking.stage_run("label", None, {"primitives": spec.to_dict()}) as tr, \
                Reporter("label", total=len(frames), unit="datasets", every_s=0) as bar:
            for f in frames:
                manifest = label_frames(f, out / f.name, spec, figure=not no_figure)
                tr.log_metrics({f"{f.name}.rows": manifest["rows"]})
                for png in sorted((out / f.name).glob("*.png")):
                    tr.log_artifact(png, f"figures/{f.name}")
                typer.echo(f"labelled {manifest['rows']} frames in {len(manifest['parts'])} parts -> {out / f.name}")
                bar.advance()
    except (ValueError, FileNotFoundError) as e:
        typer.echo(f"label failed: {e}", err=True)
        raise typer.Exit(code=2) from e


COMMANDS = {"ingest": ingest, "label": label}
