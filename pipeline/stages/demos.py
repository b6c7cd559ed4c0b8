"""`lada demos`: scripted-expert demonstrations as RLDS (or, with --report, the expert's success table)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Optional

import typer


def _ids(spec: Optional[str]) -> list[int] | None:
    """'0,3' or '0-9' or '0-4,7' -> [ints]; None stays None."""
    if spec is None:
        return None
    out: list[int] = []
    for part in spec.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if not out:
        raise typer.BadParameter(f"no indices in {spec!r}")
    return out


def demos(
    suite: str = typer.Option(..., help="suite name, e.g. libero_object, or a LIBERO-PRO suite such as libero_object_swap"),
    out: Optional[Path] = typer.Option(None, help="output folder (states/, frames/, <suite>/<version>/)"),
    per_task: int = typer.Option(50, help="demonstration attempts per task"),
    workers: int = typer.Option(2, help="worker processes (0 = in this process)"),
    tasks: Optional[str] = typer.Option(None, help="task ids, e.g. 0,3 or 0-4"),
    image_size: Optional[int] = typer.Option(None, help="rendered frame size (square; default: params "
                                             "render.image_size.<benchmark>, shared with evaluation, else 128)"),
    frame_stride: int = typer.Option(1, help="render and keep every k-th step"),
    views: str = typer.Option("image", help="RLDS image features to render, joined by commas: image (the "
                              "agentview camera, always) and wrist_image (the eye-in-hand camera)"),
    wrist: bool = typer.Option(False, help="also render the wrist camera (as --views image,wrist_image)"),
    image_encoding: str = typer.Option("jpeg", help="jpeg or png"),
    params: Path = typer.Option(Path("params.yaml"), help="params file: its `render` section (reflections, "
                                "multisample), shared with the evaluation stages, sets the render options"),
    metrics: Optional[Path] = typer.Option(None, help="metrics JSON (default reports/metrics/demos@<suite>.json)"),
    report: bool = typer.Option(False, "--report", help="run the expert on init states, write nothing"),
    inits: Optional[str] = typer.Option(None, help="with --report: init indices, e.g. 0-9 (default all)"),
) -> None:
    """Generate (resumably) or report scripted-expert demonstrations for a suite."""
    from lada.sim.base import known_suites

    wanted = [v.strip() for v in views.split(",") if v.strip()]
    bad = [v for v in wanted if v not in ("image", "wrist_image")]
    if bad or "image" not in wanted:
        typer.echo(f"lada demos: --views {views!r}: the views are image (required) and wrist_image", err=True)
        raise typer.Exit(code=2)
    wrist = wrist or "wrist_image" in wanted
    if suite not in known_suites():       # one line, before any simulator is built
        typer.echo(f"lada demos: unknown suite {suite!r}; known: {', '.join(known_suites())}", err=True)
        raise typer.Exit(code=2)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from lada.sim import demos as D

    console = Console()
    task_ids = _ids(tasks)
    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   console=console, transient=True)
    if report:
        from lada.sim.base import get_suite

        specs = [t for t in get_suite(suite) if task_ids is None or t.task_id in task_ids]
        init_ids = _ids(inits)
        n = sum(len(init_ids) if init_ids else t.num_inits for t in specs)
        with bar:
            job = bar.add_task(f"{suite} expert", total=n)
            res = D.report(suite, task_ids, init_ids, workers,
                           progress=lambda stage, r: bar.advance(job, len(r[1])))
        rates = []
        for t in specs:
            r = res[t.task_id]
            rate = sum(r) / len(r) if r else 0.0
            rates.append(rate)
            print(f"{t.task_id:3d}  {rate:5.2f}  ({sum(r)}/{len(r)})  {t.name}")
        print(f"mean success {sum(rates) / len(rates):.2f}")
        return
    if out is None:
        raise typer.BadParameter("--out is required unless --report")
    from pipeline.params import image_size as params_image_size
    from pipeline.params import load_params, render_options

    p = load_params(params) if params.exists() else {}
    size = image_size if image_size is not None else (params_image_size(p, suite) or 128)
    cfg = D.DemoConfig(per_task=per_task, workers=workers, image_size=size, frame_stride=frame_stride,
                       wrist=wrist, image_encoding=image_encoding, **render_options(p))
    from pipeline import tracking

    from lada.sim.base import get_suite
    from pipeline.progress import Reporter

    n_tasks = len([t for t in get_suite(suite) if task_ids is None or t.task_id in task_ids])
    reporters = {"record": Reporter(f"demos {suite} record", total=per_task * n_tasks, unit="episodes"),
                 "render": Reporter(f"demos {suite} render", unit="episodes")}   # as many as recorded
    with tracking.stage_run("demos", suite, {"demos": {**cfg.__dict__, "tasks": tasks}}) as run, \
            reporters["record"], reporters["render"]:
        stats = D.generate(suite, out, cfg, task_ids, progress=lambda stage, r: reporters[stage].advance())
        summary = {k: stats[k] for k in ("suite", "episodes", "failed", "steps", "dataset_dir")}
        run.log_metrics_json(metrics or Path("reports/metrics") / f"demos@{suite}.json", summary)
    console.print(json.dumps(summary))


COMMANDS = {"demos": demos}
