"""Action-embedding analysis (paper Fig. "t-SNE visualization of learned action embeddings").

(a, b): embeddings A of held-out frames from a model without LaDA pretraining and from one with
it, coloured by their full primitive triple; (c, d): the LaDA embeddings coloured by task, one
panel per translation and per rotation primitive, to show cross-task overlap. Alongside the
pictures, a number: the silhouette score of the primitive clusters, higher = more coherent.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import torch

from lada.model import LadaModel


@torch.no_grad()
def collect(model: LadaModel, batches: Iterable[Mapping[str, object]], limit: int) -> dict[str, np.ndarray]:
    """Run the encoder over batches of {image (B,H,W,3) uint8, instruction [B], translation,
    rotation, gripper (B,)} -> {"A": (N, E), "translation"/"rotation"/"gripper": (N,), "task": (N,) str}."""
    model.eval()
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("A", "translation", "rotation", "gripper", "task")}
    n = 0
    for b in batches:
        A = model.embed(b["image"], list(b["instruction"]))
        out["A"].append(torch.nn.functional.normalize(A, dim=-1).cpu().numpy())
        for k in ("translation", "rotation", "gripper"):
            out[k].append(np.asarray(b[k]))
        out["task"].append(np.asarray(b["instruction"], dtype=object))
        n += len(A)
        if n >= limit:
            break
    if n == 0:
        raise ValueError("no held-out frames to embed")
    return {k: np.concatenate(v)[:limit] for k, v in out.items()}


def embed_with_and_without(checkpoint: str, sources: Mapping[str, str], heldout_fraction: float, limit: int,
                           seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """:func:`collect` over the held-out frames of ``sources`` (name -> labelled frames dir), once
    with a model of the checkpoint's architecture left at its random initialisation ("without
    LaDA", seeded by ``seed``) and once with the pretrained checkpoint -> (without, with_lada)."""
    import dataclasses

    from lada.data.frames import PretrainDataset, collate
    from lada.policy import build_model

    trained, _, _ = build_model(checkpoint, "cpu")
    torch.manual_seed(seed)
    untrained = LadaModel(dataclasses.replace(trained.cfg, pretrained=None), trained.spec).eval()

    def batches() -> Iterable[Mapping[str, object]]:
        ds = PretrainDataset(dict(sources), None, trained.image_size, seed, split="heldout",
                             heldout_fraction=heldout_fraction)
        return torch.utils.data.DataLoader(ds, batch_size=64, collate_fn=collate)

    return collect(untrained, batches(), limit), collect(trained, batches(), limit)


def tsne_2d(x: np.ndarray, seed: int = 0, perplexity: float = 30.0) -> np.ndarray:
    """(N, E) -> (N, 2) t-SNE (scikit-learn), perplexity capped for small N."""
    from sklearn.manifold import TSNE

    p = float(min(perplexity, max(2.0, (len(x) - 1) / 3)))
    return TSNE(n_components=2, perplexity=p, init="pca", random_state=seed).fit_transform(x)


def primitive_triple(e: Mapping[str, np.ndarray]) -> np.ndarray:
    """(N,) one integer per distinct (translation, rotation, gripper) triple."""
    trip = np.stack([e["translation"], e["rotation"], e["gripper"]], axis=1).astype(np.int64)
    return np.unique(trip, axis=0, return_inverse=True)[1].reshape(-1)


def cluster_score(x: np.ndarray, labels: np.ndarray) -> float:
    """Silhouette (cosine) of ``labels`` in embedding space; NaN when fewer than two clusters."""
    from sklearn.metrics import silhouette_score

    if len(np.unique(labels)) < 2 or len(np.unique(labels)) >= len(labels):
        return float("nan")
    return float(silhouette_score(x, labels, metric="cosine"))


def plot_tsne(without: Mapping[str, np.ndarray], with_lada: Mapping[str, np.ndarray], path: str,
              seed: int = 0) -> dict[str, float]:
    """Four panels as in the paper; returns the silhouette scores it shows in the titles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pw, pl = tsne_2d(without["A"], seed), tsne_2d(with_lada["A"], seed)
    lab_w, lab_l = primitive_triple(without), primitive_triple(with_lada)
    scores = {"silhouette_without": cluster_score(without["A"], lab_w),
              "silhouette_with": cluster_score(with_lada["A"], lab_l)}
    tasks = np.unique(with_lada["task"], return_inverse=True)[1].reshape(-1)
    fig, ax = plt.subplots(1, 4, figsize=(18, 4.5))
    panels = [(pw, lab_w, f"(a) without LaDA  silhouette {scores['silhouette_without']:.3f}"),
              (pl, lab_l, f"(b) with LaDA  silhouette {scores['silhouette_with']:.3f}")]
    for a, (pts, lab, title) in zip(ax[:2], panels):
        a.scatter(pts[:, 0], pts[:, 1], c=lab, cmap="tab20", s=6)
        a.set_title(title, fontsize=9)
    for a, name, title in ((ax[2], "translation", "(c) translation primitives"),
                           (ax[3], "rotation", "(d) rotation primitives")):
        prim = with_lada[name]
        top = np.bincount(prim.astype(np.int64)).argsort()[::-1][:4]     # the four most used primitives
        sel = np.isin(prim, top)
        a.scatter(pl[~sel, 0], pl[~sel, 1], c="lightgrey", s=4)
        sc = a.scatter(pl[sel, 0], pl[sel, 1], c=tasks[sel], cmap="tab10", s=8,
                       marker="o")
        a.set_title(f"{title} (4 most frequent, colour = task)", fontsize=9)
        a.legend(*sc.legend_elements(), fontsize=6, title="task", loc="best")
    for a in ax:
        a.set_xticks([]), a.set_yticks([])
    fig.suptitle("t-SNE of action embeddings (small-scale default run)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return scores
