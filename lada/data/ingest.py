"""`lada ingest`: one TFDS/RLDS version directory -> FRAMES_SCHEMA Parquet, streaming.

Outputs in ``out_dir``: ``part-NNNNN.parquet`` (zstd; every row group holds whole episodes, so
a loader can read a row group alone and still see each episode's neighbouring steps),
``manifest.json`` (counts in / written / quarantined, per source file, sha256 of every part),
``quarantine.jsonl`` (one line per rejected record: file, record index, key, reason) and
``stats.json`` (canonical action statistics). Memory is bounded by one row group plus one record;
identical inputs give byte-identical outputs (fixed order, no timestamps).
"""

from __future__ import annotations

import io
import json
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from lada.data.schema import FRAMES_SCHEMA
from lada.data.oxe import ActionStats, EntryError, OxeEntry, check_schema, raw_action, to_canonical
from lada.data.rlds import EpisodeError, RecordError, decode_image, open_dataset, read_episodes
from lada.fileio import atomic_write, atomic_write_json
from lada.hashing import file_sha256 as sha256


@dataclass(frozen=True)
class IngestConfig:
    """Knobs of `lada ingest` (params.yaml section ``ingest``)."""

    image_size: int | None = None       # square resize (None keeps the source size and bytes)
    jpeg_quality: int = 95              # re-encoding quality when resizing
    rows_per_group: int = 512           # Parquet row group target (whole episodes, >= this many rows)
    rows_per_part: int = 65536          # start a new part file past this many rows
    max_episodes: int | None = None     # stop after this many source records (smoke runs)
    zstd_level: int = 3

    def __post_init__(self) -> None:
        if self.image_size is not None and self.image_size <= 0:
            raise ValueError(f"image_size must be positive or None, got {self.image_size}")
        if self.rows_per_group <= 0 or self.rows_per_part < self.rows_per_group:
            raise ValueError(f"need 0 < rows_per_group <= rows_per_part, got {self.rows_per_group}, "
                             f"{self.rows_per_part}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in [1, 100], got {self.jpeg_quality}")

    @classmethod
    def from_params(cls, d: dict | None) -> "IngestConfig":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown ingest params {sorted(unknown)}")
        return cls(**d)


class _PartWriter:
    """Row groups -> part files written under temporary names, renamed on finish."""

    def __init__(self, out: Path, cfg: IngestConfig) -> None:
        self.out, self.cfg = out, cfg
        self.parts: list[tuple[Path, Path, int]] = []     # (tmp, final, rows)
        self._writer: pq.ParquetWriter | None = None
        self._rows_in_part = 0

    def write(self, table: pa.Table) -> None:
        if self._writer is None or self._rows_in_part >= self.cfg.rows_per_part:
            self._open()
        self._writer.write_table(table, row_group_size=table.num_rows)
        self._rows_in_part += table.num_rows
        tmp, final, rows = self.parts[-1]
        self.parts[-1] = (tmp, final, rows + table.num_rows)

    def _open(self) -> None:
        self._close_current()
        i = len(self.parts)
        final = self.out / f"part-{i:05d}.parquet"
        tmp = self.out / f".part-{i:05d}.parquet.tmp"
        self._writer = pq.ParquetWriter(tmp, FRAMES_SCHEMA, compression="zstd",
                                        compression_level=self.cfg.zstd_level)
        self.parts.append((tmp, final, 0))
        self._rows_in_part = 0

    def _close_current(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def finish(self) -> list[dict]:
        self._close_current()
        finals = {f for _, f, _ in self.parts}
        for old in self.out.glob("part-*.parquet"):
            if old not in finals:
                old.unlink()
        out = []
        for tmp, final, rows in self.parts:
            os.replace(tmp, final)
            out.append({"file": final.name, "rows": rows, "sha256": sha256(final)})
        return out

    def abort(self) -> None:
        self._close_current()
        for tmp, _, _ in self.parts:
            tmp.unlink(missing_ok=True)




def _check_images(frames: list[bytes], key: str, size: int | None, quality: int) -> list[bytes]:
    """Decode every frame once (undecodable -> EntryError naming the step); resize if asked."""
    from PIL import Image

    out = []
    for i, b in enumerate(frames):
        try:
            img = decode_image(b)
        except Exception as e:  # noqa: BLE001 - PIL raises many types for bad bytes
            raise EntryError(key, f"step {i}: undecodable image: {e}") from e
        if size is None or img.shape[:2] == (size, size):
            out.append(bytes(b))
            continue
        pil = Image.fromarray(img[..., 0] if img.shape[-1] == 1 else img).resize(
            (size, size), Image.BILINEAR)
        buf = io.BytesIO()
        pil.save(buf, format="JPEG", quality=quality)
        out.append(buf.getvalue())
    return out


def episode_table(ep: Any, entry: OxeEntry, dataset: str, episode_id: str,
                  cfg: IngestConfig) -> tuple[pa.Table, np.ndarray]:
    """One decoded RLDS episode -> (FRAMES_SCHEMA table of T rows, (T, 7) canonical actions).

    Raises EntryError (missing key, wrong action length, non-finite action, empty episode,
    undecodable image) naming the key."""
    f, T = ep.features, ep.num_steps
    start = 1 if entry.drop_first_step else 0
    if T - start <= 0:
        raise EntryError("steps", f"empty episode ({T} steps)")
    for key in entry.required_keys():
        if key not in f:
            raise EntryError(key, "missing")
    raw = raw_action(f, entry, T)[start:]
    if not np.isfinite(raw).all():
        bad = int(np.flatnonzero(~np.isfinite(raw).all(axis=1))[0]) + start
        raise EntryError(entry.action_keys[0], f"non-finite action at step {bad}")
    gsrc = None
    if "key" in entry.gripper:
        gsrc = np.asarray(f[entry.gripper["key"]], dtype=np.float32).reshape(T, -1)[start:]
    action = to_canonical(raw, entry, gsrc)
    n = T - start
    images = f[entry.image_key][start:]
    if len(images) != n:
        raise EntryError(entry.image_key, f"{len(images)} images for {n} steps")
    cols: dict[str, Any] = {
        "dataset": pa.array([dataset] * n, pa.string()),
        "episode_id": pa.array([episode_id] * n, pa.string()),
        "step": pa.array(np.arange(n, dtype=np.int32)),
        "is_first": pa.array(np.arange(n) == 0),
        "is_last": pa.array(np.arange(n) == n - 1),
        "instruction": pa.array(_instructions(f[entry.language_key], T, entry.language_key)[start:],
                                pa.string()),
        "image": pa.array(_check_images(images, entry.image_key, cfg.image_size, cfg.jpeg_quality),
                          pa.binary()),
    }
    wrist = f.get(entry.wrist_key) if entry.wrist_key else None
    cols["wrist_image"] = (pa.array(_check_images(wrist[start:], entry.wrist_key, cfg.image_size,
                                                  cfg.jpeg_quality), pa.binary())
                           if wrist is not None else pa.nulls(n, pa.binary()))
    state = f.get(entry.state_key) if entry.state_key else None
    cols["state"] = (_list_array(np.asarray(state, dtype=np.float32).reshape(T, -1)[start:])
                     if state is not None else pa.nulls(n, pa.list_(pa.float32())))
    cols["action"] = pa.FixedSizeListArray.from_arrays(pa.array(action.ravel()), 7)
    cols["raw_action"] = _list_array(raw)
    return pa.Table.from_pydict(cols, schema=FRAMES_SCHEMA), action


def _list_array(x: np.ndarray) -> pa.Array:
    """(N, D) float32 -> list<float32> array of N rows (vectorised, no per-row Python)."""
    n, d = x.shape
    offsets = pa.array(np.arange(0, n * d + 1, d, dtype=np.int32))
    return pa.ListArray.from_arrays(offsets, pa.array(np.ascontiguousarray(x, np.float32).ravel()))


def _instructions(v: Any, T: int, key: str) -> list[str]:
    if isinstance(v, str):
        return [v.rstrip("\x00")] * T
    if isinstance(v, list) and len(v) == T and all(isinstance(s, str) for s in v):
        return [s.rstrip("\x00") for s in v]
    raise EntryError(key, f"expected {T} strings, got {type(v).__name__}")


def ingest(source: str | os.PathLike, entry: OxeEntry, out_dir: str | os.PathLike,
           dataset: str | None = None, cfg: IngestConfig | None = None,
           progress: Callable[[int], None] | None = None) -> dict:
    """Ingest one TFDS version directory; returns the manifest dict (also written to disk).
    ``progress(frames)`` is called after each episode read (written or quarantined).

    Fails at once (DatasetLayoutError / EntryError) when the directory is not TFDS-shaped or its
    features.json lacks a key the entry needs; bad records are quarantined and the run goes on.
    """
    cfg = cfg or IngestConfig()
    ds = open_dataset(source)
    check_schema(ds.features, entry, str(ds.path))
    name = dataset or entry.name
    out = Path(out_dir)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    per_file = {s.name: {"episodes_in": 0, "episodes_written": 0, "episodes_quarantined": 0,
                         "frames_written": 0} for s in ds.shards}
    quarantine: list[dict] = []
    stats = ActionStats()
    errors: list = []
    writer = _PartWriter(out, cfg)
    pending: list[pa.Table] = []
    pending_rows = 0
    totals = {"episodes_in": 0, "episodes_written": 0, "episodes_quarantined": 0,
              "frames_written": 0, "frames_quarantined": 0}

    def reject(file: str, index: int, key: str, reason: str, frames: int = 0) -> None:
        fname = Path(file).name
        quarantine.append({"file": fname, "record_index": index, "key": key, "reason": reason})
        per_file[fname]["episodes_in"] += 1
        per_file[fname]["episodes_quarantined"] += 1
        totals["episodes_in"] += 1
        totals["episodes_quarantined"] += 1
        totals["frames_quarantined"] += frames

    def drain_errors() -> None:
        for e in errors:
            key = e.key if isinstance(e, EpisodeError) else "<record>"
            reject(e.file, e.record_index, key, e.reason)
        errors.clear()

    try:
        for ep in read_episodes(ds.path, decode_images=False, on_error="skip", errors=errors):
            drain_errors()
            if cfg.max_episodes is not None and totals["episodes_in"] >= cfg.max_episodes:
                break
            fname = Path(ep.file).name
            episode_id = f"{name}/{fname}/{ep.record_index:06d}"
            try:
                table, action = episode_table(ep, entry, name, episode_id, cfg)
            except EntryError as e:
                reject(ep.file, ep.record_index, e.key, e.reason, ep.num_steps)
                if progress is not None:
                    progress(0)
                continue
            stats.update(action)
            per_file[fname]["episodes_in"] += 1
            per_file[fname]["episodes_written"] += 1
            per_file[fname]["frames_written"] += table.num_rows
            totals["episodes_in"] += 1
            totals["episodes_written"] += 1
            totals["frames_written"] += table.num_rows
            pending.append(table)
            pending_rows += table.num_rows
            if progress is not None:
                progress(table.num_rows)
            if pending_rows >= cfg.rows_per_group:
                writer.write(pa.concat_tables(pending))
                pending, pending_rows = [], 0
        drain_errors()
        if totals["episodes_written"] == 0:
            first = (f"; {quarantine[0]['file']} record {quarantine[0]['record_index']}: {quarantine[0]['reason']}"
                     if quarantine else "")
            raise ValueError(f"no episode of {ds.path} could be ingested: {totals['episodes_quarantined']} "
                             f"record(s) rejected in {len(ds.shards)} shard(s){first}")
        if pending:
            writer.write(pa.concat_tables(pending))
        parts = writer.finish()
    except BaseException:
        writer.abort()
        if created:                       # nothing of a failed run is left behind
            shutil.rmtree(out, ignore_errors=True)
        raise
    manifest = {
        "dataset": name, "entry": entry.name, "source": str(source),
        "source_name": ds.name, "source_version": ds.version,
        **totals, "files": per_file, "parts": parts, "config": asdict(cfg),
        "schema": [f.name for f in FRAMES_SCHEMA],
    }
    atomic_write(out / "quarantine.jsonl", "".join(json.dumps(q, sort_keys=True) + "\n" for q in quarantine))
    atomic_write_json(out / "stats.json", {name: stats.result()})
    atomic_write_json(out / "manifest.json", manifest)
    return manifest
