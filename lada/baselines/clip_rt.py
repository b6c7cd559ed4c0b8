"""CLIP-RT* (Kang et al., re-implemented by the paper with the same backbone as LaDA), with the
vocabulary of CLIP-RT's own LIBERO classifier.

Context: ``c = normalize(v) + normalize(l)`` (image features and the features of the instruction
wrapped in CLIP-RT's :data:`PROMPT`). Vocabulary (:class:`Vocabulary`): one group of language
motions per arm axis (x, y, z, roll, pitch, yaw), each with a zero phrase ("do not move the arm
forward or backward") and signed magnitudes fitted to the training actions (:func:`fit_vocabulary`:
1-D k-means over each axis's non-zero values, per sign, in the controller's units: metres and
radians a control step), and a gripper group of two absolute commands, "open the gripper" and
"close the gripper". A frame's labels are one phrase per group (7 positives): the nearest magnitude
of each axis and its gripper command. Loss: CLIP-RT's multi-positive sigmoid binary cross-entropy of
``scale · cos(c, phrase) + bias`` against those positives, over the context × vocabulary matrix.
Inference: the best phrase of every group; their motions are summed into one action, and the
gripper is opened or closed at every step (no "keep the gripper" class, so no state is needed).
OFT's no-op frames (no arm motion, gripper unchanged) are not trained on (:func:`is_noop`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# CLIP-RT's text query is not the bare instruction but this motion question, from its published
# code (github.com/clip-rt/clip-rt: the README's usage example and the LIBERO evaluation scripts'
# ``CLIP_RT_PROMPT``); it steers the text tower towards motion rather than object semantics.
PROMPT = "what motion should the robot arm perform to complete the instruction '{}'?"


def prompted(instructions: list[str]) -> list[str]:
    """Instructions wrapped in CLIP-RT's :data:`PROMPT`, as its training and evaluation encode them."""
    return [PROMPT.format(i) for i in instructions]


AXES = ("x", "y", "z", "roll", "pitch", "yaw")
GROUPS = (*AXES, "gripper")                     # a frame has one positive phrase in each group
GRIPPER = len(AXES)                             # the gripper group's index (and action column)
MAGNITUDES_PER_SIGN = 3                         # k of the k-means on each sign of each axis
# OFT's no-op test (openvla-oft's LIBERO regeneration script): the arm part of the [-1, 1] action
# has norm below 1e-4 and the gripper command equals the previous one. The same 1e-4 of full scale
# separates an axis's "zero" values from the non-zero ones that the k-means clusters.
NOOP_NORM = 1e-4
OSC_SCALE = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])     # canonical units at |OSC action| = 1

# (negative, positive, zero) phrases per axis: robot base frame, +x forward, +y left, +z up; a
# positive rotation is counter-clockwise seen from the positive end of the axis
_AXIS_PHRASES = (
    ("move the arm backward", "move the arm forward", "do not move the arm forward or backward"),
    ("move the arm right", "move the arm left", "do not move the arm left or right"),
    ("lower the arm", "raise the arm", "do not move the arm up or down"),
    ("roll the arm clockwise", "roll the arm counterclockwise", "do not roll the arm"),
    ("pitch the arm clockwise", "pitch the arm counterclockwise", "do not pitch the arm"),
    ("yaw the arm clockwise", "yaw the arm counterclockwise", "do not yaw the arm"),
)
OPEN_PHRASE, CLOSE_PHRASE = "open the gripper", "close the gripper"

_ONES = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten", "eleven",
         "twelve", "thirteen", "fourteen", "fifteen", "sixteen", "seventeen", "eighteen", "nineteen")
_TENS = ("", "", "twenty", "thirty", "forty", "fifty", "sixty", "seventy", "eighty", "ninety")


def _int_words(n: int) -> str:
    if n < 20:
        return _ONES[n]
    if n < 100:
        return _TENS[n // 10] + ("" if n % 10 == 0 else "-" + _ONES[n % 10])
    if n < 1000:
        rest = n % 100
        return _ONES[n // 100] + " hundred" + ("" if rest == 0 else " " + _int_words(rest))
    raise ValueError(f"no words for {n} (at most 999)")


def number_words(text: str) -> str:
    """A non-negative decimal numeral as CLIP-RT's phrases spell it: "2" -> "two", "1.25" ->
    "one point two five"."""
    whole, _, frac = text.partition(".")
    out = _int_words(int(whole))
    return out + (" point " + " ".join(_ONES[int(d)] for d in frac) if frac else "")


def _magnitude_texts(magnitudes: np.ndarray) -> list[str]:
    """Numerals for the distinct positive magnitudes of one axis and sign: two significant digits
    ("1.5", "0.34", "12"), more where two of them would read the same."""
    for digits in range(2, 8):
        texts = [np.format_float_positional(float(m), precision=digits, unique=False, fractional=False, trim="-")
                 for m in magnitudes]
        if len(set(texts)) == len(texts):
            return texts
    return [repr(float(m)) for m in magnitudes]


def _kmeans_1d(x: np.ndarray, k: int, iters: int = 100) -> np.ndarray:
    """Sorted centroids of a deterministic 1-D k-means (Lloyd's, started at the quantiles
    (i + 0.5) / k, which are distinct, sorted points of the data); at most ``k``, fewer where the
    data have fewer distinct values (empty clusters are dropped)."""
    x = np.sort(np.asarray(x, dtype=np.float64))
    uniq = np.unique(x)
    if len(uniq) <= k:
        return uniq
    c = np.unique(np.quantile(x, (np.arange(k) + 0.5) / k, method="nearest"))
    for _ in range(iters):
        cut = np.searchsorted(x, (c[1:] + c[:-1]) / 2)          # 1-D: nearest centroid = between midpoints
        parts = [p for p in np.split(x, cut) if len(p)]
        new = np.array([p.mean() for p in parts])
        if len(new) == len(c) and np.allclose(new, c, rtol=0, atol=1e-12):
            c = new
            break
        c = new
    return np.sort(c)


def is_noop(actions: np.ndarray, prev_gripper: np.ndarray) -> np.ndarray:
    """(N, 7) canonical actions, (N,) previous canonical gripper -> (N,) bool: OFT's no-op frames."""
    a = np.asarray(actions, dtype=np.float64)
    arm = np.linalg.norm(a[:, :6] / OSC_SCALE, axis=1)
    return (arm < NOOP_NORM) & ((a[:, 6] > 0.5) == (np.asarray(prev_gripper, dtype=np.float64) > 0.5))


@dataclass(frozen=True)
class Vocabulary:
    """CLIP-RT*'s language motions: per arm axis the sorted signed values it can move by (0 among
    them; canonical metres or radians a step), and the gripper's two commands.

    Phrase ids run axis by axis in value order, then "open", "close": group ``g``'s phrases are
    ``ids[g]`` (``slice``s into the vocabulary). ``to_dict``/``from_dict`` carry it in a checkpoint."""

    values: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        if len(self.values) != len(AXES):
            raise ValueError(f"a vocabulary has values for {len(AXES)} axes, got {len(self.values)}")
        for axis, v in zip(AXES, self.values):
            if list(v) != sorted(set(v)) or 0.0 not in v:
                raise ValueError(f"axis {axis}: values must be distinct, sorted and include 0, got {v}")

    # ---- layout
    @property
    def sizes(self) -> tuple[int, ...]:
        """Phrases per group (x, y, z, roll, pitch, yaw, gripper)."""
        return (*(len(v) for v in self.values), 2)

    @property
    def size(self) -> int:
        return sum(self.sizes)

    @property
    def ids(self) -> tuple[slice, ...]:
        starts = np.concatenate([[0], np.cumsum(self.sizes)])
        return tuple(slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:]))

    @property
    def open_id(self) -> int:
        return self.ids[GRIPPER].start

    @property
    def close_id(self) -> int:
        return self.ids[GRIPPER].start + 1

    def group_of(self) -> np.ndarray:
        """(P,) the group index of each phrase."""
        return np.repeat(np.arange(len(GROUPS)), self.sizes)

    @property
    def phrases(self) -> list[str]:
        """The P language motions in id order, e.g. "move the arm forward by one point two centimeters"."""
        out: list[str] = []
        for axis, (neg, pos, zero) in enumerate(_AXIS_PHRASES):
            v = np.asarray(self.values[axis])
            scale, unit = (100.0, "centimeters") if axis < 3 else (180.0 / np.pi, "degrees")
            texts = {}
            for sign in (-1, 1):
                vs = v[np.sign(v) == sign]
                texts.update(zip(vs.tolist(), _magnitude_texts(np.abs(vs) * scale)))
            out += [zero if x == 0 else
                    f"{pos if x > 0 else neg} by {number_words(texts[x])} {unit[:-1] if texts[x] == '1' else unit}"
                    for x in v.tolist()]
        return out + [OPEN_PHRASE, CLOSE_PHRASE]

    def phrase_actions(self) -> np.ndarray:
        """(P, 7) the canonical action part of each phrase: an axis value, or the gripper command
        (0 open, 1 close); zero elsewhere, so a frame's action is the sum over its 7 phrases."""
        out = np.zeros((self.size, 7))
        for axis, sl in enumerate(self.ids[:GRIPPER]):
            out[sl, axis] = self.values[axis]
        out[self.close_id, 6] = 1.0
        return out

    # ---- encode / decode
    def encode(self, actions: np.ndarray) -> np.ndarray:
        """(N, 7) canonical actions -> (N, 7) phrase ids, one per group: each axis's nearest value
        (a tie goes to the smaller value), and the absolute gripper command (> 0.5: close)."""
        a = np.asarray(actions, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != 7:
            raise ValueError(f"actions must be (N, 7), got {a.shape}")
        out = np.empty((len(a), len(GROUPS)), dtype=np.int64)
        for axis, sl in enumerate(self.ids[:GRIPPER]):
            v = np.asarray(self.values[axis])
            out[:, axis] = sl.start + np.abs(a[:, axis, None] - v[None, :]).argmin(1)
        out[:, GRIPPER] = np.where(a[:, 6] > 0.5, self.close_id, self.open_id)
        return out

    def decode(self, ids: np.ndarray) -> np.ndarray:
        """(N, 7) phrase ids, one per group -> (N, 7) float32 canonical actions (their sum)."""
        ids = np.asarray(ids, dtype=np.int64)
        if ids.ndim != 2 or ids.shape[1] != len(GROUPS):
            raise ValueError(f"ids must be (N, {len(GROUPS)}), got {ids.shape}")
        if (self.group_of()[ids] != np.arange(len(GROUPS))).any():
            raise ValueError("each column of ids must name a phrase of its own group")
        return self.phrase_actions()[ids].sum(1).astype(np.float32)

    def best(self, scores: torch.Tensor | np.ndarray) -> np.ndarray:
        """(N, P) phrase scores -> (N, 7) the best phrase id of every group."""
        s = torch.as_tensor(scores).float()
        return torch.stack([sl.start + s[:, sl].argmax(1) for sl in self.ids], dim=1).cpu().numpy()

    # ---- checkpoint form
    def to_dict(self) -> dict[str, Any]:
        return {"axes": list(AXES), "values": [list(v) for v in self.values]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "Vocabulary":
        if list(d.get("axes", [])) != list(AXES):
            raise ValueError(f"vocabulary axes {d.get('axes')} are not {list(AXES)}")
        return cls(tuple(tuple(float(x) for x in v) for v in d["values"]))


def fit_vocabulary(actions: np.ndarray, per_sign: int = MAGNITUDES_PER_SIGN) -> Vocabulary:
    """(N, 7) canonical training actions (no-op frames already dropped) -> the vocabulary: per axis
    0 and the centroids of a 1-D k-means (k = ``per_sign``) over the negative and over the positive
    values whose magnitude exceeds :data:`NOOP_NORM` of the controller's full scale. Deterministic:
    the same multiset of actions gives the same vocabulary in any row order."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7 or len(a) == 0:
        raise ValueError(f"fitting a vocabulary needs (N >= 1, 7) actions, got {a.shape}")
    values = []
    for axis in range(len(AXES)):
        x = a[:, axis]
        nz = np.abs(x) > NOOP_NORM * OSC_SCALE[axis]
        neg, pos = _kmeans_1d(x[nz & (x < 0)], per_sign), _kmeans_1d(x[nz & (x > 0)], per_sign)
        values.append(tuple(float(v) for v in np.concatenate([neg, [0.0], pos])))
    return Vocabulary(tuple(values))


# ---- the model side --------------------------------------------------------------------------------

def context(v: torch.Tensor, l: torch.Tensor) -> torch.Tensor:
    """(B, E) image and instruction features -> (B, E) CLIP-RT context."""
    return F.normalize(v, dim=-1) + F.normalize(l, dim=-1)


def multi_hot(labels: torch.Tensor, size: int) -> torch.Tensor:
    """(N, G) phrase ids -> (N, size) float targets, 1 at each row's G phrases."""
    return torch.zeros(labels.shape[0], size, device=labels.device).scatter_(1, labels.long(), 1.0)


def clip_rt_loss(ctx: torch.Tensor, keys: torch.Tensor, labels: torch.Tensor, logit_scale: torch.Tensor,
                 logit_bias: torch.Tensor, keep: torch.Tensor | None = None) -> torch.Tensor:
    """CLIP-RT's multi-positive sigmoid BCE over ``scale·cos(ctx_i, key_j) + bias``: ``ctx (N, D)``,
    the vocabulary's phrase features ``keys (P, D)``, ``labels (N, G)`` each row's positive phrase
    ids; the mean over the kept rows (``keep (N,)`` bool; None: all) and the P phrases."""
    logits = logit_scale.exp() * (F.normalize(ctx, dim=-1) @ F.normalize(keys, dim=-1).T) + logit_bias
    bce = F.binary_cross_entropy_with_logits(logits.float(), multi_hot(labels, keys.shape[0]), reduction="none")
    if keep is None:
        return bce.mean()
    w = keep.to(bce.dtype)[:, None]
    # an all-no-op batch gives 0 (and a zero gradient), not NaN
    return (bce * w).sum() / (w.sum() * keys.shape[0]).clamp_min(1.0)


class ClipRtObjective(nn.Module):
    """The learnable sigmoid temperature and bias (SigLIP's initialisation: scale log 10, bias -10)."""

    def __init__(self, init_scale: float = float(np.log(10.0)), init_bias: float = -10.0) -> None:
        super().__init__()
        self.logit_scale = nn.Parameter(torch.tensor(init_scale))
        self.logit_bias = nn.Parameter(torch.tensor(init_bias))

    def forward(self, ctx: torch.Tensor, keys: torch.Tensor, labels: torch.Tensor,
                keep: torch.Tensor | None = None) -> torch.Tensor:
        return clip_rt_loss(ctx, keys, labels, self.logit_scale, self.logit_bias, keep)

    @torch.no_grad()
    def predict(self, ctx: torch.Tensor, class_text: torch.Tensor, vocabulary: Vocabulary) -> np.ndarray:
        """(B, D) contexts, (P, D) phrase features -> (B, 7) the best phrase id of every group
        (cosine ranks as the sigmoid does: scale > 0 and one bias for all phrases)."""
        return vocabulary.best(F.normalize(ctx.float(), dim=-1) @ F.normalize(class_text.float(), dim=-1).T)
