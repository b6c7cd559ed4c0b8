"""Resumable batch streams over training datasets, sharded over ranks.

Two kinds of dataset are accepted:

* map-style (``__len__`` + ``__getitem__``): an endless stream of seeded epoch permutations; the
  global batch ``k`` is positions ``[k·B, (k+1)·B)`` of that stream and rank ``r`` takes its
  ``r``-th slice, so 1 process with batch B and W processes with B/W each see the same global
  batches (what the DDP equivalence relies on). The cursor is ``k``.
* iterable (``torch.utils.data.IterableDataset``, e.g. ``lada.data.frames.PretrainDataset``, which
  shards itself by rank): read in local batches of B/W, restarted (``set_epoch`` when it has one)
  when exhausted. Resuming replays the seeded stream and skips the consumed batches.

Items are dicts of tensors and strings; :func:`collate` stacks them.
"""

from __future__ import annotations

from typing import Any, Callable, Iterator

import torch
from torch.utils.data import DataLoader, Dataset, IterableDataset


def collate(items: list[dict[str, Any]]) -> dict[str, Any]:
    """list of item dicts -> dict of stacked tensors (B, ...) and lists of strings."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    out: dict[str, Any] = {}
    for k, v in items[0].items():
        vals = [it[k] for it in items]
        if isinstance(v, torch.Tensor):
            out[k] = torch.stack(vals)
        elif isinstance(v, (int, float, bool)):
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


def is_map_style(ds: Any) -> bool:
    return not isinstance(ds, IterableDataset) and hasattr(ds, "__len__") and hasattr(ds, "__getitem__")


class _StreamBatches(torch.utils.data.Sampler):
    """Index lists of this rank's share of global batches ``start, start+1, ...`` (map-style)."""

    def __init__(self, n: int, global_batch: int, rank: int, world: int, seed: int, start: int) -> None:
        self.n, self.b, self.rank, self.world, self.seed, self.start = n, global_batch, rank, world, seed, start

    def _perm(self, epoch: int) -> torch.Tensor:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g)

    def __iter__(self) -> Iterator[list[int]]:
        local = self.b // self.world
        pos = self.start * self.b
        epoch, perm = -1, None
        buf: list[int] = []
        while True:
            e = pos // self.n
            if e != epoch:
                epoch, perm = e, self._perm(e)
            take = min(self.b - len(buf), self.n - pos % self.n)
            buf.extend(perm[pos % self.n: pos % self.n + take].tolist())
            pos += take
            if len(buf) == self.b:
                yield buf[self.rank * local:(self.rank + 1) * local]
                buf = []


class BatchStream:
    """``next(stream)`` -> this rank's collated batch; ``state_dict()`` -> the cursor."""

    def __init__(self, dataset: Dataset, global_batch: int, rank: int = 0, world: int = 1, seed: int = 0,
                 num_workers: int = 0, collate_fn: Callable[[list], Any] = collate) -> None:
        if global_batch % world:
            raise ValueError(f"global batch {global_batch} is not divisible by the {world} ranks")
        self.dataset, self.global_batch, self.rank, self.world = dataset, global_batch, rank, world
        self.seed, self.num_workers, self.collate_fn = seed, num_workers, collate_fn
        self.map_style = is_map_style(dataset)
        if self.map_style and len(dataset) == 0:
            raise ValueError("training dataset is empty")
        self.batches = 0        # global batches handed out so far
        self.epoch = 0          # iterable datasets: passes started
        self._it: Iterator | None = None

    def _loader(self, **kw: Any) -> DataLoader:
        return DataLoader(self.dataset, num_workers=self.num_workers, collate_fn=self.collate_fn,
                          persistent_workers=False, **kw)

    def _open(self) -> None:
        if self.map_style:
            sampler = _StreamBatches(len(self.dataset), self.global_batch, self.rank, self.world,
                                     self.seed, self.batches)
            self._it = iter(self._loader(batch_sampler=sampler))
            return
        # replay the seeded stream from its start and skip what was consumed
        target, self.batches, self.epoch = self.batches, 0, 0
        self._restart()
        for _ in range(target):
            self._next_iterable()

    def _restart(self) -> None:
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(self.epoch)
        self._it = iter(self._loader(batch_size=self.global_batch // self.world, drop_last=True))

    def _next_iterable(self) -> Any:
        assert self._it is not None
        try:
            batch = next(self._it)
        except StopIteration:
            self.epoch += 1
            self._restart()
            try:
                batch = next(self._it)
            except StopIteration:
                raise ValueError("training dataset yields fewer items than one batch per rank") from None
        self.batches += 1
        return batch

    def __next__(self) -> Any:
        if self._it is None:
            self._open()
        if not self.map_style:
            return self._next_iterable()
        self.batches += 1
        return next(self._it)

    def __iter__(self) -> "BatchStream":
        return self

    def state_dict(self) -> dict[str, int]:
        return {"batches": self.batches, "epoch": self.epoch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.batches = int(state["batches"])
        self._it = None


def eval_batches(dataset: Dataset, batch_size: int, max_batches: int, collate_fn: Callable = collate) -> Iterator[Any]:
    """The first ``max_batches`` batches of a held-out dataset, in its own (deterministic) order."""
    if is_map_style(dataset):
        n = min(len(dataset), batch_size * max_batches)
        idx = list(range(n))
        for i in range(0, n, batch_size):
            yield collate_fn([dataset[j] for j in idx[i:i + batch_size]])
        return
    loader = DataLoader(dataset, batch_size=batch_size, collate_fn=collate_fn)
    for k, batch in enumerate(loader):
        if k >= max_batches:
            break
        yield batch


def check_splits(cfg: Any, train_data: Any, heldout_data: Any, kind: str) -> None:
    """Refuse to train when the split by ``heldout_fraction`` leaves the training or the held-out
    split of ``cfg.sources`` without a row (datasets offering ``has_rows``)."""
    for split, data in (("training", train_data), ("held-out", heldout_data)):
        if hasattr(data, "has_rows") and not data.has_rows():
            raise ValueError(f"{kind}: the {split} split of sources {sorted(cfg.sources)} is empty "
                             f"(heldout_fraction {cfg.heldout_fraction}: the split is by episode; "
                             f"give more episodes or change heldout_fraction)")


def feature_cache(cfg: Any, model: Any) -> Any:
    """The run's :class:`lada.data.features.FeatureCache` (``cfg.feature_root``/<source> for every
    source, checked against the model's trunk), or None when the run trains from frames."""
    if cfg.feature_root is None:
        return None
    from pathlib import Path

    from lada.data.features import FeatureCache, model_signature
    if "image" not in model.frozen_trunks():
        raise ValueError(f"feature_root {cfg.feature_root}: cached features need a frozen image trunk "
                         f"(model.freeze: towers), the model has freeze {model.cfg.freeze!r}")
    dirs = {name: Path(cfg.feature_root) / name for name in cfg.sources}
    return FeatureCache(dirs, expect=model_signature(model))


def _with_features(cfg: Any) -> dict[str, str]:
    """The run's data folders for its inputs fingerprint: its sources and, when it reads cached
    features, their cache folders (a rebuilt cache restarts a resumable run)."""
    out = dict(cfg.sources)
    if cfg.feature_root is not None:
        from pathlib import Path
        out.update({f"features/{n}": str(Path(cfg.feature_root) / n) for n in cfg.sources})
    return out
