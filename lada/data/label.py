"""`lada label`: add primitive ids and descriptions to ingested frames.

Per row group (whole episodes, as ingest wrote them): ``decompose`` the canonical action column
in one call, map the (translation, rotation, gripper) triple to its description through a
dictionary of the distinct triples (``describe`` runs on those only), append the four columns
and write the row group out unchanged otherwise — the image bytes are never touched or copied
into Python. Outputs: ``part-*.parquet`` (LABELLED_SCHEMA), ``vocab.json`` (phrase and count of
every id), ``primitives.png`` (usage histogram per dataset), ``stats.json`` copied from the
input, and ``label_manifest.json`` (sha256 of every part).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from lada.data.frames import LABELLED_SCHEMA, part_files
from lada.data.ingest import sha256
from lada.fileio import atomic_write, atomic_write_json
from lada.primitives import Primitives, PrimitiveSpec, decompose, describe

PRIMS = ("translation", "rotation", "gripper")
_CHUNK = 8192


def label_actions(actions: np.ndarray, spec: PrimitiveSpec) -> tuple[Primitives, pa.Array]:
    """(N, 7) canonical actions -> (Primitives of (N,) int16, (N,) string descriptions)."""
    actions = np.asarray(actions)
    # decompose in cache-sized chunks: its temporaries then stay in cache (measured ~25% faster)
    chunks = [decompose(actions[i:i + _CHUNK], spec) for i in range(0, len(actions), _CHUNK)]
    p = Primitives(*(np.concatenate([c[k] for c in chunks]) if chunks else np.zeros(0, np.int16)
                     for k in range(3)))
    key = (p.translation.astype(np.int64) * spec.n_rotation + p.rotation) * spec.n_gripper + p.gripper
    # the id triple space is small: a lookup table replaces a sort-based np.unique
    present = np.bincount(key, minlength=spec.n_translation * spec.n_rotation * spec.n_gripper) > 0
    uniq = np.flatnonzero(present)
    inv = (np.cumsum(present) - 1)[key].astype(np.int32)
    g = uniq % spec.n_gripper
    r = (uniq // spec.n_gripper) % spec.n_rotation
    t = uniq // (spec.n_gripper * spec.n_rotation)
    phrases = describe(Primitives(t.astype(np.int16), r.astype(np.int16), g.astype(np.int16)), spec)
    return p, pc.take(pa.array(phrases, pa.string()), pa.array(inv))


def label_table(table: pa.Table, spec: PrimitiveSpec) -> tuple[pa.Table, Primitives]:
    """A FRAMES_SCHEMA table -> the same table plus the LABEL_FIELDS columns."""
    n = table.num_rows
    actions = np.asarray(table.column("action").combine_chunks().flatten(), dtype=np.float32).reshape(n, 7)
    p, desc = label_actions(actions, spec)
    base = table.select([f.name for f in LABELLED_SCHEMA if f.name not in (*PRIMS, "description")])
    cols = list(base.columns) + [pa.array(p.translation), pa.array(p.rotation), pa.array(p.gripper), desc]
    return pa.Table.from_arrays(cols, schema=LABELLED_SCHEMA), p


def check_frames(frames_dir: str | os.PathLike) -> list[Path]:
    """The part files of an ingested frames directory, each opened and its columns checked:
    ``FileNotFoundError`` / ``ValueError`` naming the directory or file otherwise."""
    src = Path(frames_dir)
    if not src.is_dir():
        raise FileNotFoundError(f"frames directory not found: {src} (no part-*.parquet files to label)")
    files = part_files(src)
    for f in files:
        try:
            names = pq.ParquetFile(f).schema_arrow.names
        except (OSError, ValueError) as e:   # pyarrow's ArrowInvalid is a ValueError
            raise ValueError(f"{f}: not a Parquet file ({' '.join(str(e).split())})") from None
        missing = {"action", "dataset", "episode_id"} - set(names)
        if missing:
            raise ValueError(f"{f}: not ingested frames (missing columns {sorted(missing)})")
    return files


def label_frames(frames_dir: str | os.PathLike, out_dir: str | os.PathLike,
                 spec: PrimitiveSpec | None = None, figure: bool = True) -> dict:
    """Label every part of ``frames_dir`` into ``out_dir``; returns the label manifest."""
    spec = spec or PrimitiveSpec()
    src, out = Path(frames_dir), Path(out_dir)
    if src.resolve() == out.resolve():
        raise ValueError(f"{out}: label output must differ from its input")
    files = check_frames(src)            # every input part is readable before anything is written
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    counts: dict[str, dict[str, np.ndarray]] = {}
    parts, written = [], []
    try:
        for f in files:
            pf = pq.ParquetFile(f)
            tmp = out / f".{f.name}.tmp"
            written.append(tmp)
            with pq.ParquetWriter(tmp, LABELLED_SCHEMA, compression="zstd") as w:
                for rg in range(pf.num_row_groups):
                    table, p = label_table(pf.read_row_group(rg), spec)
                    w.write_table(table, row_group_size=table.num_rows)
                    _count(counts, table.column("dataset"), p, spec)
            rows = pf.metadata.num_rows
            os.replace(tmp, out / f.name)
            parts.append({"file": f.name, "rows": rows, "sha256": sha256(out / f.name)})
    except BaseException:
        for tmp in written:
            tmp.unlink(missing_ok=True)
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    for old in out.glob("part-*.parquet"):
        if old.name not in {p["file"] for p in parts}:
            old.unlink()
    vocab = {name: {prim: [{"id": i, "phrase": ph, "count": int(c[prim][i])}
                           for i, ph in enumerate(spec.vocab(prim))] for prim in PRIMS}
             for name, c in sorted(counts.items())}
    atomic_write_json(out / "vocab.json", {"spec": spec.to_dict(), "datasets": vocab}, indent=1)
    if (src / "stats.json").exists():
        atomic_write(out / "stats.json", (src / "stats.json").read_bytes())
    if figure:
        histogram_png(counts, spec, out / "primitives.png")
    manifest = {"frames": str(src), "rows": int(sum(p["rows"] for p in parts)), "parts": parts,
                "spec": spec.to_dict()}
    atomic_write_json(out / "label_manifest.json", manifest)
    return manifest


def _count(counts: dict, datasets: pa.ChunkedArray, p: Primitives, spec: PrimitiveSpec) -> None:
    names = datasets.to_numpy(zero_copy_only=False)
    sizes = spec.sizes()
    for name in np.unique(names):
        sel = names == name
        c = counts.setdefault(str(name), {k: np.zeros(sizes[k], np.int64) for k in PRIMS})
        for prim, ids in zip(PRIMS, p):
            c[prim] += np.bincount(ids[sel].astype(np.int64), minlength=sizes[prim])


def histogram_png(counts: dict, spec: PrimitiveSpec, path: Path) -> None:
    """One row of bar charts (translation, rotation, gripper id usage) per dataset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted(counts) or ["(empty)"]
    fig, axes = plt.subplots(len(names), 3, figsize=(15, 2.6 * len(names)), squeeze=False,
                             gridspec_kw={"width_ratios": [spec.n_translation, spec.n_rotation, 6]})
    for row, name in enumerate(names):
        for col, prim in enumerate(PRIMS):
            ax = axes[row][col]
            c = counts.get(name, {}).get(prim, np.zeros(spec.sizes()[prim]))
            ax.bar(np.arange(len(c)), c, color=("C0", "C1", "C2")[col])
            ax.set_title(f"{name}: {prim}", fontsize=9)
            ax.set_xlabel("id", fontsize=8)
            if prim == "gripper":
                ax.set_xticks([0, 1], ["open", "close"])
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=80, metadata={"Software": None})
    plt.close(fig)
    os.replace(tmp, path)
