"""Compare two folders of DVC metrics files: the reproducibility contract's same-machine check.

    python scripts/compare_metrics.py FIRST SECOND [--only 'pretrain@*' ...]

Same commit, same params, same machine: every number a stage reports must be bit-identical
(docs/measurements.md, "Reproducibility contract"). What a run measures of itself, not of the
method, is left out: wall-clock seconds and rates (``seconds``, ``*_per_s``), dates, ``host``
and the git ``dirty`` flag (a `dvc exp run` workspace and the applied checkout differ in it). Exit 1, listing each differing key, when any number differs or
a file is missing on one side; 0 otherwise.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import re
import sys
from pathlib import Path
from typing import Any, Iterator

# keys that measure the run itself (time, speed, where it ran), matched against each leaf's dotted path
VOLATILE = re.compile(r"(^|\.)(seconds|\w+_seconds|wall_s|elapsed_s|date|\w+_per_s|host|dirty)(\.|$)")


def leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from leaves(v, f"{prefix}.{i}")
    else:
        yield prefix, obj


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The dotted keys whose values differ (volatile keys left out)."""
    la = {k: v for k, v in leaves(a) if not VOLATILE.search(k)}
    lb = {k: v for k, v in leaves(b) if not VOLATILE.search(k)}
    out = []
    for k in sorted(set(la) | set(lb)):
        if k not in la or k not in lb:
            out.append(f"{k}: only in {'first' if k in la else 'second'}")
        elif la[k] != lb[k]:
            out.append(f"{k}: {la[k]!r} != {lb[k]!r}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("first", type=Path)
    ap.add_argument("second", type=Path)
    ap.add_argument("--only", nargs="*", default=["*"], help="file name patterns (default: all *.json)")
    args = ap.parse_args(argv)
    names = sorted({p.name for d in (args.first, args.second) for p in d.glob("*.json")
                    if any(fnmatch.fnmatch(p.stem, pat) or fnmatch.fnmatch(p.name, pat) for pat in args.only)})
    if not names:
        print(f"no metrics files matching {args.only} in {args.first} or {args.second}", file=sys.stderr)
        return 1
    bad = 0
    for name in names:
        fa, fb = args.first / name, args.second / name
        if not fa.is_file() or not fb.is_file():
            print(f"{name}: missing in {'second' if fa.is_file() else 'first'}")
            bad += 1
            continue
        diffs = compare(json.loads(fa.read_text()), json.loads(fb.read_text()))
        if diffs:
            bad += 1
            print(f"{name}: {len(diffs)} differing values")
            for d in diffs[:20]:
                print(f"  {d}")
    print(f"{len(names) - bad}/{len(names)} metrics files identical (volatile keys left out)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
