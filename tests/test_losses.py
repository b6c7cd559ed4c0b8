import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from lada.losses import AdaptiveWeights, dual_path_contrastive, imitation_loss, soft_info_nce
from lada.soft_labels import hard_label_matrix, soft_label_matrix


def test_soft_label_matrix_by_hand():
    t = np.array([0, 0, 1, 1])
    r = np.array([2, 3, 2, 3])
    g = np.array([0, 1, 1, 0])
    S = soft_label_matrix(t, r, g, weights=(2.0, 1.0, 1.0))
    expected = np.array([
        [4, 2, 1, 1],      # i=0: with j=1 share t (2); j=2 share r (1); j=3 share g (1)
        [2, 4, 1, 1],      # i=1: with j=0 t; j=2 g; j=3 r
        [1, 1, 4, 2],
        [1, 1, 2, 4],
    ]) / 4.0
    np.testing.assert_allclose(S, expected)
    H = hard_label_matrix(t, r, g)
    np.testing.assert_array_equal(H, np.eye(4))
    St = soft_label_matrix(torch.tensor(t), torch.tensor(r), torch.tensor(g), weights=(2.0, 1.0, 1.0))
    assert isinstance(St, torch.Tensor)
    np.testing.assert_allclose(St.numpy(), expected)
    # rows of a local batch against the columns of a global one
    Sg = soft_label_matrix((t[:2], t), (r[:2], r), (g[:2], g))
    assert Sg.shape == (2, 4)
    with pytest.raises(ValueError):
        soft_label_matrix(t, r, g, weights=(0, 0, 0))


def test_soft_info_nce_by_hand():
    # unit vectors at known angles: cos(q_i, k_j) is set by hand
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    k = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    cos = np.array([[1, 0, -1], [0, 1, 0], [1, 0, -1]], dtype=np.float64)
    tau = 0.5
    targets = torch.tensor([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0]])
    logits = cos / tau
    logp = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    tn = targets.numpy() / targets.numpy().sum(1, keepdims=True)
    expected = -(tn * logp).sum(1).mean()
    got = soft_info_nce(q, k, targets, tau).item()
    assert got == pytest.approx(expected, rel=1e-6)
    # worked number for row 0: -(0.5*log softmax(2,0,-2)[0] + 0.5*log softmax[1])
    z = math.log(math.exp(2) + 1 + math.exp(-2))
    row0 = -(0.5 * (2 - z) + 0.5 * (0 - z))
    assert -(tn[0] * logp[0]).sum() == pytest.approx(row0)


def test_identity_targets_equal_standard_info_nce():
    torch.manual_seed(0)
    q, k = torch.randn(8, 16), torch.randn(8, 16)
    tau = 0.07
    logits = F.normalize(q, dim=-1) @ F.normalize(k, dim=-1).T / tau
    ce = F.cross_entropy(logits, torch.arange(8))
    assert soft_info_nce(q, k, torch.eye(8), tau).item() == pytest.approx(ce.item(), rel=1e-6)


def test_dual_path_combines_branches():
    torch.manual_seed(1)
    A, P = torch.randn(6, 8), torch.randn(6, 8)
    S = soft_label_matrix(torch.tensor([0, 0, 1, 1, 2, 2]), torch.zeros(6, dtype=torch.long),
                          torch.tensor([0, 1, 0, 1, 0, 1]))
    out = dual_path_contrastive(A, P, S, 0.1, lam=0.5)
    assert out["L_a"].item() == pytest.approx(soft_info_nce(A, A, S, 0.1).item())
    assert out["L_m"].item() == pytest.approx(soft_info_nce(A, P, S, 0.1).item())
    assert out["L_CL"].item() == pytest.approx(out["L_a"].item() + 0.5 * out["L_m"].item())


def test_imitation_loss_is_mean_of_heads():
    torch.manual_seed(2)
    logits = {"translation": torch.randn(4, 31), "rotation": torch.randn(4, 31), "gripper": torch.randn(4, 2)}
    targets = {"translation": torch.tensor([0, 3, 5, 30]), "rotation": torch.tensor([1, 1, 1, 1]),
               "gripper": torch.tensor([0, 1, 1, 0])}
    want = sum(F.cross_entropy(logits[n], targets[n]) for n in logits) / 3
    assert imitation_loss(logits, targets).item() == pytest.approx(want.item())
    with pytest.raises(KeyError):
        imitation_loss({"translation": logits["translation"]}, targets)


def test_adaptive_weights_scripted_sequence():
    aw = AdaptiveWeights(window=2)
    # MA over the last two values, current included
    assert aw.update(3.0, 1.0) == pytest.approx((0.75, 0.25))            # MA 3, 1
    assert aw.update(1.0, 1.0) == pytest.approx((2 / 3, 1 / 3))          # MA 2, 1
    assert aw.update(1.0, 3.0) == pytest.approx((1 / 3, 2 / 3))          # MA 1, 2 (3.0 slid out)
    w_il, w_cl = aw.update(torch.tensor(2.0), torch.tensor(2.0))         # tensors are detached floats
    assert w_il + w_cl == pytest.approx(1.0) and isinstance(w_il, float)
    clone = AdaptiveWeights(1)
    clone.load_state_dict(aw.state_dict())
    assert clone.update(5.0, 5.0) == aw.update(5.0, 5.0)
    assert AdaptiveWeights(3).update(0.0, 0.0) == (0.5, 0.5)


def test_target_entropy_and_excess_by_hand():
    from lada.losses import excess_summary, soft_info_nce_rows, target_entropy_rows
    targets = torch.tensor([[1.0, 1.0, 0.0], [0.0, 2.0, 2.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    H = target_entropy_rows(targets)
    np.testing.assert_allclose(H.numpy(), [math.log(2), math.log(2), 0.0, math.log(3)], rtol=1e-6)
    # identical queries and keys: every logit equal, the softmax is uniform -> loss = ln M per row
    q = torch.ones(4, 2)
    rows = soft_info_nce_rows(q, torch.ones(3, 2), targets, 0.1)
    np.testing.assert_allclose(rows.numpy(), [math.log(3)] * 4, rtol=1e-6)
    s = excess_summary(float(rows.sum()), float(H.sum()), 4 * math.log(3), 4)
    assert s["excess"] == pytest.approx(s["uniform"]) and s["excess_ratio"] == pytest.approx(1.0)
    assert s["uniform"] == pytest.approx(math.log(3) - (2 * math.log(2) + math.log(3)) / 4)
    # keys at angle θ with softmax(cos/τ) = (0.8, 0.2): the targets (0.8, 0.2) leave no excess
    tau = 0.5
    cos1 = 1 - tau * math.log(4)
    keys = torch.tensor([[1.0, 0.0], [cos1, math.sqrt(1 - cos1 ** 2)]])
    t = torch.tensor([[0.8, 0.2]])
    loss = float(soft_info_nce_rows(torch.tensor([[1.0, 0.0]]), keys, t, tau)[0])
    h = float(target_entropy_rows(t)[0])
    assert h == pytest.approx(-(0.8 * math.log(0.8) + 0.2 * math.log(0.2)))
    s = excess_summary(loss, h, math.log(2), 1)
    assert s["excess"] == pytest.approx(0.0, abs=1e-6) and s["uniform"] == pytest.approx(math.log(2) - h)
    # the wrong way round, (0.2, 0.8): excess = KL((0.2, 0.8) || (0.8, 0.2))
    loss = float(soft_info_nce_rows(torch.tensor([[1.0, 0.0]]), keys, t.flip(1), tau)[0])
    assert excess_summary(loss, h, math.log(2), 1)["excess"] == pytest.approx(0.6 * math.log(4), rel=1e-5)
    with pytest.raises(ValueError):
        excess_summary(0.0, 0.0, 0.0, 0)


def test_expected_label_matrix_is_s_for_certain_heads_and_flat_for_ignorant_ones():
    """What a model's primitive heads imply for S: certain and right -> S itself (soft and hard);
    uniform -> the same value for every pair of different frames."""
    import torch

    from lada.soft_labels import expected_label_matrix, hard_label_matrix, soft_label_matrix
    g = torch.Generator().manual_seed(0)
    ids = [torch.randint(0, c, (12,), generator=g) for c in (7, 7, 2)]
    onehot = [torch.nn.functional.one_hot(i, c).double() for i, c in zip(ids, (7, 7, 2))]
    w = (4.0, 2.0, 1.0)
    assert torch.allclose(expected_label_matrix(onehot, w), soft_label_matrix(*ids, weights=w).double())
    assert torch.equal(expected_label_matrix(onehot, None), hard_label_matrix(*ids).double())
    flat = expected_label_matrix([torch.full((12, c), 1.0 / c, dtype=torch.float64) for c in (7, 7, 2)], w)
    off = flat[~torch.eye(12, dtype=torch.bool)]
    assert torch.allclose(off, torch.full_like(off, (4 / 7 + 2 / 7 + 1 / 2) / 7)) and torch.all(flat.diag() == 1)
