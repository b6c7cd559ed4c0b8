"""CLIP-RT*'s vocabulary in training: fitted to the training split's actions, and the held-out
metrics of its per-group predictions.

The vocabulary (:class:`lada.baselines.clip_rt.Vocabulary`) is fitted once per run from the
training split's actions with OFT's no-op frames dropped (:func:`fit_training_vocabulary`), goes
into the checkpoint payload as ``clip_rt_vocabulary``, and the policy decodes with it. A resumed run
refits it from the same data and gets the same vocabulary (the fit is deterministic).

:class:`GroupTally` counts what cannot hide a missing grasp: per-group accuracy (x, y, z, roll,
pitch, yaw, gripper) against each group's majority phrase, the gripper command's accuracy with no
previous state fed in, the recall of closed and open frames, and the recall of the frames where the
command changes (closing, opening) -- the 1-2 % of frames a policy that never grasps gets wrong.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping

import numpy as np
import torch

from lada.baselines.clip_rt import GROUPS, GRIPPER, Vocabulary, fit_vocabulary, is_noop


def _source_actions(sources: Mapping[str, str], heldout_fraction: float,
                    row_filter: Callable[[str, Any], np.ndarray] | None) -> tuple[np.ndarray, np.ndarray]:
    """The training split's (N, 7) canonical actions and (N,) previous gripper commands, read from
    the frames directories' ``action`` column (no images decoded); ``row_filter(name, table)`` is
    the dataset's own row filter (task ratios, instruction lists)."""
    import pyarrow.parquet as pq

    from lada.data.frames import heldout_mask, part_files, prev_gripper
    acts, prevs = [], []
    for name in sorted(sources):
        for f in part_files(sources[name]):
            t = pq.read_table(f, columns=["episode_id", "step", "instruction", "action"])
            n = t.num_rows
            a = np.asarray(t.column("action").combine_chunks().flatten(), dtype=np.float32).reshape(n, 7)
            keep = ~heldout_mask(t.column("episode_id").to_numpy(zero_copy_only=False), heldout_fraction)
            if row_filter is not None:
                keep &= row_filter(name, t)
            acts.append(a[keep])
            prevs.append(prev_gripper(a, t.column("step").to_numpy())[keep])
    return np.concatenate(acts), np.concatenate(prevs)


def _item_actions(data: Any, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 7) actions and (N,) previous gripper of up to ``limit`` items of an injected dataset
    (pretraining items' ``action``, or the first of fine-tuning items' ``actions``)."""
    from lada.train.data import is_map_style
    items: Iterable[Any] = ((data[i] for i in range(min(len(data), limit))) if is_map_style(data)
                            else (it for _, it in zip(range(limit), data)))
    acts, prevs = [], []
    for it in items:
        a = it["action"] if "action" in it else it["actions"][0]
        acts.append(np.asarray(a, dtype=np.float32))
        prevs.append(float(it["prev_gripper"]))
    return np.stack(acts), np.asarray(prevs, dtype=np.float32)


def fit_training_vocabulary(train_data: Any, sources: Mapping[str, str] | None, heldout_fraction: float,
                            limit: int = 20000) -> Vocabulary:
    """The vocabulary of a run: fitted to the training split's non-no-op actions, read from
    ``sources`` where the run has them (every training frame), else from up to ``limit`` items of
    the injected ``train_data``."""
    if sources:
        actions, prev = _source_actions(sources, heldout_fraction, getattr(train_data, "_filter", None))
    else:
        actions, prev = _item_actions(train_data, limit)
    keep = ~is_noop(actions, prev)
    if not keep.any():
        raise ValueError("every training frame is a no-op: no CLIP-RT* vocabulary can be fitted")
    return fit_vocabulary(actions[keep])


def motion_labels(vocabulary: Vocabulary, actions: np.ndarray, prev_gripper: np.ndarray
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """(n, 7) canonical actions, (n,) previous gripper -> ((n, 7) phrase ids, (n,) bool: trained
    on, i.e. not a no-op)."""
    return (torch.from_numpy(vocabulary.encode(actions)),
            torch.from_numpy(~is_noop(actions, prev_gripper)))


class GroupTally:
    """Held-out counts of per-group predictions, summed over batches and (by the caller) ranks."""

    # count slots after the per-group hits: frames, all groups right, closed frames, closed right,
    # open frames, open right, closing frames, closing right, opening frames, opening right
    _EXTRA = ("frames", "all", "closed", "closed_hit", "open", "open_hit",
              "closing", "closing_hit", "opening", "opening_hit")

    def __init__(self, vocabulary: Vocabulary) -> None:
        self.vocabulary = vocabulary
        self.counts = torch.zeros(len(GROUPS) + len(self._EXTRA) + vocabulary.size, dtype=torch.float64)

    def add(self, pred: np.ndarray, true: np.ndarray, prev_gripper: np.ndarray, keep: np.ndarray) -> None:
        """(n, 7) predicted and true phrase ids, (n,) previous gripper, (n,) rows to count."""
        keep = np.asarray(keep, dtype=bool)
        p, t = np.asarray(pred)[keep], np.asarray(true)[keep]
        prev = np.asarray(prev_gripper, dtype=np.float64)[keep] > 0.5
        hit = p == t                                                         # (m, 7)
        closed = t[:, GRIPPER] == self.vocabulary.close_id
        g_hit = hit[:, GRIPPER]
        vals = [*hit.sum(0), len(t), hit.all(1).sum(),
                closed.sum(), (g_hit & closed).sum(), (~closed).sum(), (g_hit & ~closed).sum(),
                (closed & ~prev).sum(), (g_hit & closed & ~prev).sum(),
                (~closed & prev).sum(), (g_hit & ~closed & prev).sum()]
        n = len(GROUPS) + len(self._EXTRA)
        self.counts[:n] += torch.tensor([float(v) for v in vals], dtype=torch.float64)
        self.counts[n:] += torch.bincount(torch.from_numpy(t.reshape(-1)), minlength=self.vocabulary.size).double()

    def summary(self, counts: torch.Tensor | None = None) -> dict[str, Any]:
        """The metrics of ``counts`` (default: this tally's; pass the rank-summed vector)."""
        c = (self.counts if counts is None else counts).tolist()
        hits, extra = c[:len(GROUPS)], dict(zip(self._EXTRA, c[len(GROUPS):len(GROUPS) + len(self._EXTRA)]))
        hist = np.asarray(c[len(GROUPS) + len(self._EXTRA):])
        frames = max(extra["frames"], 1.0)

        def rate(num: str, den: str) -> float | None:
            return extra[num] / extra[den] if extra[den] > 0 else None
        return {
            "frames": int(extra["frames"]),
            "group_accuracy": {g: h / frames for g, h in zip(GROUPS, hits)},
            "group_majority": {g: float(hist[sl].max()) / frames for g, sl in zip(GROUPS, self.vocabulary.ids)},
            "action_accuracy": extra["all"] / frames,          # every group right: the exact action
            "gripper_accuracy": hits[GRIPPER] / frames,        # absolute command, no previous state fed in
            "gripper_recall": {"close": rate("closed_hit", "closed"), "open": rate("open_hit", "open")},
            # the frames where the command flips: where a never-grasping policy fails
            "gripper_event_recall": {"closing": rate("closing_hit", "closing"),
                                     "opening": rate("opening_hit", "opening")},
            "gripper_events": {"closing": int(extra["closing"]), "opening": int(extra["opening"])},
        }
