"""`lada serve-policy`: serve one fine-tuned checkpoint (LaDA or CLIP-RT*) to a robot over openpi's
WebSocket protocol (lada.serve, docs/deployment.md). Not a DVC stage; `lada serve` (report.py) is
the Prefect deployment server, a different thing."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import typer


def serve_policy(
    checkpoint: Path = typer.Option(..., help="fine-tuned checkpoint (models/finetune/<variant>-<benchmark>/model.pt)"),
    host: str = typer.Option("127.0.0.1", help="address to bind: loopback by default; 0.0.0.0 serves the network"),
    port: int = typer.Option(8000, help="TCP port (0: any free port, logged)"),
    device: str = typer.Option("cpu", help="cpu | cuda | cuda:N"),
    action_space: str = typer.Option("osc_pose", help="osc_pose (robosuite env units, gripper -1 open/+1 close) | canonical (m, rad, gripper 0/1)"),
    variant: Optional[str] = typer.Option(None, help="variant reported in the metadata (default: from the run folder name)"),
    benchmark: Optional[str] = typer.Option(None, help="benchmark reported in the metadata (default: from the run folder name)"),
    max_batch: int = typer.Option(8, help="largest micro-batch of concurrent requests (1: no batching)"),
    max_wait_ms: float = typer.Option(5.0, help="how long the first request of a batch waits for others (<= 5)"),
    max_message_mb: float = typer.Option(16.0, help="largest request accepted; larger ones get an error reply"),
    threads: Optional[int] = typer.Option(None, help="torch and BLAS CPU threads, as training's `threads` (default: torch's)"),
) -> None:
    """Serve a policy at ws://HOST:PORT/ (GET /healthz answers 200 once it is loaded)."""
    if not checkpoint.is_file():
        raise typer.BadParameter(f"checkpoint not found: {checkpoint}")
    if device != "cpu" and not device.startswith("cuda"):
        raise typer.BadParameter(f"--device must be cpu or cuda[:N], got {device!r}")
    if action_space not in ("osc_pose", "canonical"):
        raise typer.BadParameter(f"--action-space must be osc_pose or canonical, got {action_space!r}")
    if max_batch < 1 or not 0 <= max_wait_ms <= 5:
        raise typer.BadParameter("need --max-batch >= 1 and 0 <= --max-wait-ms <= 5")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    if threads:
        from lada.train.loop import configure_threads
        configure_threads(threads)
    from lada.serve.server import serve_checkpoint
    serve_checkpoint(checkpoint, host, port, device, action_space, variant, benchmark, max_batch, max_wait_ms,
                     int(max_message_mb * (1 << 20)))


def ui(
    host: str = typer.Option("127.0.0.1", help="address the MLflow UI binds"),
    port: int = typer.Option(5000, help="TCP port of the MLflow UI"),
    print_only: bool = typer.Option(False, "--print-url", help="print the address and exit"),
) -> None:
    """The MLflow UI on the project's store, opened on the training runs (prints the address)."""
    import os
    import subprocess
    import sys

    from pipeline import tagging, tracking
    uri = tracking.tracking_uri()
    address = tagging.ui_address(f"http://{host}:{port}", uri)
    typer.echo(address)
    if print_only:
        return
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", uri, "--host", host, "--port", str(port)]
    if uri.startswith("sqlite:"):
        cmd += ["--default-artifact-root", str(tracking.project_root() / "mlartifacts")]
    raise typer.Exit(subprocess.call(cmd, env={**os.environ, "MLFLOW_DISABLE_TELEMETRY": "true"}))


COMMANDS = {"serve-policy": serve_policy, "ui": ui}
