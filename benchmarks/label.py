"""Labelling throughput: vectorised `lada label` vs a per-row Python implementation.

Prints actions labelled per second for (a) ``label_actions`` on an (N, 7) array and (b)
``label_table`` on a FRAMES table that carries image bytes (checked to pass through untouched:
same Arrow buffer), and the ratio against labelling one row at a time with the same functions.
Targets: >= 2 M actions/s, ratio >= 100x.

    .venv/bin/python benchmarks/label.py [--rows 2000000] [--row-sample 5000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pyarrow as pa

from lada.data.frames import FRAMES_SCHEMA
from lada.data.label import label_actions, label_table
from lada.primitives import Primitives, PrimitiveSpec, decompose, describe


def synthetic_actions(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.empty((n, 7), np.float32)
    a[:, :3] = rng.normal(0, 0.015, (n, 3))
    a[:, 3:6] = rng.normal(0, 0.08, (n, 3))
    a[:, 6] = rng.integers(0, 2, n)
    return a


def frames_table(a: np.ndarray, image_bytes: int) -> pa.Table:
    n = len(a)
    blob = np.random.default_rng(1).integers(0, 256, n * image_bytes, dtype=np.uint8)
    images = pa.BinaryArray.from_buffers(pa.binary(), n, [None, pa.py_buffer(
        np.arange(0, (n + 1) * image_bytes, image_bytes, dtype=np.int32)), pa.py_buffer(blob)])
    steps = np.arange(n, dtype=np.int32) % 100
    cols = {"dataset": pa.array(np.full(n, "bench", object), pa.string()),
            "episode_id": pa.array((np.arange(n) // 100).astype(str).astype(object), pa.string()),
            "step": pa.array(steps), "is_first": pa.array(steps == 0), "is_last": pa.array(steps == 99),
            "instruction": pa.array(np.full(n, "pick up the cup", object), pa.string()),
            "image": images, "wrist_image": pa.nulls(n, pa.binary()),
            "state": pa.nulls(n, pa.list_(pa.float32())),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(a.ravel()), 7),
            "raw_action": pa.ListArray.from_arrays(pa.array(np.arange(0, 7 * n + 1, 7, dtype=np.int32)),
                                                   pa.array(a.ravel()))}
    return pa.Table.from_pydict(cols, schema=FRAMES_SCHEMA)


def per_row(a: np.ndarray, spec: PrimitiveSpec) -> tuple[list[tuple[int, int, int]], list[str]]:
    """The same labelling, one row at a time (what a naive implementation does)."""
    ids, desc = [], []
    for row in a:
        p = decompose(row[None, :], spec)
        ids.append((int(p.translation[0]), int(p.rotation[0]), int(p.gripper[0])))
        desc.append(describe(p, spec)[0])
    return ids, desc


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=2_000_000)
    ap.add_argument("--row-sample", type=int, default=5000)
    ap.add_argument("--image-bytes", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    spec = PrimitiveSpec()
    a = synthetic_actions(args.rows)
    t_arr = best_of(lambda: label_actions(a, spec), args.repeats)
    table = frames_table(a, args.image_bytes)
    t_tab = best_of(lambda: label_table(table, spec), args.repeats)
    out, _ = label_table(table, spec)
    src_img, dst_img = table.column("image").chunk(0), out.column("image").chunk(0)
    untouched = src_img.buffers()[2].address == dst_img.buffers()[2].address and src_img.equals(dst_img)
    sample = a[: args.row_sample]
    t_row = best_of(lambda: per_row(sample, spec), 1)
    ids, desc = per_row(sample, spec)
    p, d = label_actions(sample, spec)
    same = ids == list(zip(p.translation.tolist(), p.rotation.tolist(), p.gripper.tolist())) \
        and desc == d.to_pylist()
    rate_arr, rate_tab, rate_row = args.rows / t_arr, args.rows / t_tab, args.row_sample / t_row
    print(f"rows={args.rows}  vectorised label_actions: {rate_arr / 1e6:.2f} M actions/s "
          f"({t_arr:.3f} s)")
    print(f"label_table with {args.image_bytes}-byte images: {rate_tab / 1e6:.2f} M actions/s "
          f"({t_tab:.3f} s); image bytes untouched (same buffer): {untouched}")
    print(f"per-row Python ({args.row_sample} rows): {rate_row:.0f} actions/s; identical labels: {same}")
    print(f"ratio vectorised/per-row: label_actions {rate_arr / rate_row:.0f}x, "
          f"label_table {rate_tab / rate_row:.0f}x")
    ok = rate_tab >= 2e6 and rate_tab / rate_row >= 100 and untouched and same
    print("targets (>= 2 M/s, >= 100x, untouched, identical):", "met" if ok else "NOT met")


if __name__ == "__main__":
    main()
