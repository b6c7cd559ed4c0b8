import numpy as np

from lada.embeddings import cluster_score, plot_tsne, primitive_triple, tsne_2d


def _fake(n, seed, spread):
    """Embeddings whose clusters follow the primitive triple with a given spread."""
    rng = np.random.default_rng(seed)
    t = rng.integers(0, 3, n)
    r = rng.integers(0, 2, n)
    g = rng.integers(0, 2, n)
    centres = rng.normal(size=(12, 16))
    lab = (t * 4 + r * 2 + g)
    A = centres[lab] + spread * rng.normal(size=(n, 16))
    return {"A": A, "translation": t, "rotation": r, "gripper": g,
            "task": np.array([f"task {i % 3}" for i in range(n)], dtype=object)}


def test_scores_order_and_figure(tmp_path):
    tight, loose = _fake(150, 0, 0.05), _fake(150, 0, 3.0)
    assert cluster_score(tight["A"], primitive_triple(tight)) > cluster_score(loose["A"], primitive_triple(loose))
    assert tsne_2d(tight["A"][:20]).shape == (20, 2)
    path = tmp_path / "tsne.png"
    scores = plot_tsne(loose, tight, str(path))
    assert path.stat().st_size > 10_000 and path.read_bytes()[:4] == b"\x89PNG"
    assert scores["silhouette_with"] > scores["silhouette_without"]
    assert np.isnan(cluster_score(tight["A"][:3], np.zeros(3)))
