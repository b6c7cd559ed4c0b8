"""The soft-label matrix S of paper eq. (1) and the hard variant of the "w/o SCL" ablation.

``S_ij = (wt·[t_i = t_j] + wr·[r_i = r_j] + wg·[g_i = g_j]) / (wt + wr + wg)``: how many (weighted)
primitives two actions share. Works on numpy arrays or torch tensors and returns the same kind.
Rows may index a local batch and columns a global (all-gathered) one: ``t`` may be a pair
``(t_rows, t_cols)``.
"""

from __future__ import annotations

from typing import Any, Sequence


def _match(x: Any) -> Any:
    rows, cols = x if isinstance(x, tuple) else (x, x)
    return rows[:, None] == cols[None, :]


def _to_float(m: Any) -> Any:
    return m.float() if hasattr(m, "float") and not hasattr(m, "astype") else m.astype("float32")


def soft_label_matrix(t: Any, r: Any, g: Any, weights: Sequence[float] = (1.0, 1.0, 1.0)) -> Any:
    """(N,) ids ×3 -> (N, N) float in [0, 1]; (N,) and (M,) pairs give (N, M)."""
    wt, wr, wg = (float(w) for w in weights)
    if min(wt, wr, wg) < 0 or wt + wr + wg <= 0:
        raise ValueError(f"soft-label weights must be >= 0 with a positive sum, got {tuple(weights)}")
    s = wt * _to_float(_match(t)) + wr * _to_float(_match(r)) + wg * _to_float(_match(g))
    return s / (wt + wr + wg)


def hard_label_matrix(t: Any, r: Any, g: Any) -> Any:
    """(N, N): 1 where all three primitives match, else 0."""
    return _to_float(_match(t) & _match(r) & _match(g))


def expected_label_matrix(probs: Sequence[Any], weights: Sequence[float] | None = None) -> Any:
    """The contrastive targets a model would *expect* from its own primitive predictions.

    ``probs``: for each primitive (translation, rotation, gripper) an (N, C) tensor of predicted
    class probabilities. Two different frames match on a primitive with probability
    ``Σ_c p_i(c) p_j(c)`` (independent predictions); a frame always matches itself. ``weights``:
    the soft S of :func:`soft_label_matrix` (the weighted mean of the three match probabilities),
    or None for :func:`hard_label_matrix` (all three match: their product). (N, N) torch float.
    Used as similarities it gives the reference excess of
    :func:`lada.train.pretraining.evaluate` (what a model that knew no more about a frame's
    primitives than its heads would reach)."""
    import torch
    matches = [p @ p.T for p in probs]                                          # (N, N) each
    if weights is None:
        s = matches[0] * matches[1] * matches[2]
    else:
        w = [float(x) for x in weights]
        s = sum(wi * m for wi, m in zip(w, matches)) / sum(w)
    return s.fill_diagonal_(1.0) if isinstance(s, torch.Tensor) else s
