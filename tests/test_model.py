import copy

import pytest
import torch

from lada.losses import AdaptiveWeights, dual_path_contrastive, imitation_loss
from lada.model import LadaModel, ModelConfig, count_parameters
from lada.primitives import decompose, describe
from lada.soft_labels import soft_label_matrix


def _batch(model, n=8, seed=0):
    from tests.conftest import make_actions

    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (n, 64, 64, 3), dtype=torch.uint8, generator=g)
    actions = make_actions(n, seed=seed)
    p = decompose(actions, model.spec)
    return images, ["pick up the bowl"] * (n // 2) + ["open the drawer"] * (n - n // 2), p, describe(p, model.spec)


def test_shapes(tiny_model):
    m = tiny_model
    images, instr, p, desc = _batch(m)
    pixels = m.preprocess(images)
    assert pixels.shape == (8, 3, m.image_size, m.image_size) and pixels.dtype == torch.float32
    A = m.action_embedding(pixels, m.tokenize(instr))
    assert A.shape == (8, m.embed_dim)
    logits = m.primitive_logits(A)
    assert {k: v.shape[1] for k, v in logits.items()} == m.spec.sizes()
    assert m.predict_actions(A).shape == (8, 4, 7)
    P = m.encode_descriptions(desc)
    assert P.shape == (8, m.embed_dim)
    # de-duplicated encoding gives the same rows as encoding every string
    torch.testing.assert_close(P, m.encode_text(m.tokenize(desc)), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        m.preprocess(images.float())


def test_full_objective_reaches_every_trainable_parameter():
    torch.manual_seed(0)
    m = LadaModel(ModelConfig(chunk=2))
    images, instr, p, desc = _batch(m, n=6, seed=1)
    ids = {k: torch.as_tensor(v, dtype=torch.long) for k, v in p._asdict().items()}
    S = soft_label_matrix(ids["translation"], ids["rotation"], ids["gripper"], weights=(1, 1, 1))
    weights = AdaptiveWeights(10)
    opt = torch.optim.SGD(m.parameters(), lr=0.1)
    # Two steps: ModifiedResNet zero-initialises the last BatchNorm scale of every residual branch
    # (so each block starts as the identity), which leaves the branch's other weights without
    # gradient until one step has moved that scale off zero.
    for _ in range(2):
        opt.zero_grad()
        A = m.action_embedding(m.preprocess(images), m.tokenize(instr))
        P = m.encode_descriptions(desc)
        cl = dual_path_contrastive(A, P, S, temperature=0.07, lam=1.0)["L_CL"]
        il = imitation_loss(m.primitive_logits(A), ids)
        w_il, w_cl = weights.update(il.item(), cl.item())
        ft = (m.predict_actions(A) ** 2).mean()        # the action head joins in fine-tuning
        (w_cl * cl + w_il * il + ft).backward()
        opt.step()
    missing = [n for n, q in m.named_parameters() if q.requires_grad and (q.grad is None or not q.grad.abs().sum() > 0)]
    # the text encoder's logit_scale is not used by LaDA's objective (τ is a fixed hyper-parameter)
    assert [n for n in missing if n != "clip.logit_scale"] == []


def test_freeze_options():
    m = LadaModel(ModelConfig(freeze="vision"))
    assert not any(q.requires_grad for n, q in m.clip.named_parameters() if n.startswith("visual."))
    assert any(q.requires_grad for n, q in m.clip.named_parameters() if not n.startswith("visual."))
    c = count_parameters(m)
    assert 0 < c["trainable"] < c["total"]
    with pytest.raises(ValueError, match="freeze"):
        ModelConfig(freeze="half")


def test_fuse_standardises_image_features_that_share_one_large_component(tiny_model):
    """Frames of one scene give image features = a shared component + small differences; the
    fused input must carry the differences at unit scale (else every frame looks the same)."""
    m = tiny_model.train()
    g = torch.Generator().manual_seed(0)
    shared = 10 * torch.randn(1, m.embed_dim, generator=g)
    v = shared + 0.01 * torch.randn(64, m.embed_dim, generator=g)        # cos(v_i, v_j) ~ 1
    l = torch.randn(1, m.embed_dim, generator=g).expand(64, -1)
    fused = m.fuse(v, l)                                                  # FiLM starts as identity
    assert fused.std(0).mean().item() == pytest.approx(1.0, abs=0.05)
    assert fused.mean(0).abs().max().item() < 1e-3
    # at eval the running statistics are used: a batch of one frame works (the policy's case)
    m.eval()
    assert m.fuse(v[:1], l[:1]).shape == (1, m.embed_dim)
    m.train()


def test_tokenize_cache_gives_the_tokenizers_rows_in_order(tiny_model):
    texts = ["move left fast", "pick up the black bowl", "move left fast", "close the gripper"]
    first = tiny_model.tokenize(texts)
    assert torch.equal(first, tiny_model._tokenizer(texts))
    again = tiny_model.tokenize(list(reversed(texts)))            # all rows now come from the cache
    assert torch.equal(again, tiny_model._tokenizer(list(reversed(texts))))
    assert tiny_model.tokenize([]).shape[0] == 0


def test_heads_see_standardised_embeddings(tiny_model):
    """A large component shared by every row of A must not reach the primitive or action heads
    (contrastive pretraining leaves one; see LadaModel.predict_actions)."""
    was, saved = tiny_model.training, copy.deepcopy(tiny_model.state_dict())   # BN running stats
    tiny_model.train()
    A = torch.randn(16, tiny_model.embed_dim)
    shifted = A * 0.1 + 50.0                    # same per-row differences, huge shared offset
    with torch.no_grad():
        a, b = tiny_model.predict_actions(A), tiny_model.predict_actions(shifted)
        la, lb = tiny_model.primitive_logits(A), tiny_model.primitive_logits(shifted)
    tiny_model.load_state_dict(saved)
    tiny_model.train(was)
    assert torch.allclose(a, b, atol=1e-2)          # un-normalised, the offset moves them by O(10)
    for n in la:
        assert torch.allclose(la[n], lb[n], atol=1e-2)


def test_trimmed_text_encoding_is_the_full_context_function_with_its_gradients(tiny_model):
    """``encode_text(trim=True)`` runs the tower on the positions up to the batch's last
    end-of-text token only: features and every parameter gradient match the full context."""
    from lada.baselines.clip_rt import Vocabulary, prompted
    m = copy.deepcopy(tiny_model).train()
    vocab = Vocabulary(((-0.02, 0.0, 0.013), (0.0, 0.004), (-0.011, 0.0), (0.0,), (0.0,), (-0.5, 0.0, 0.087)))
    texts = vocab.phrases + prompted(["pick up the black bowl and place it on the plate"])
    tokens = m.tokenize(texts)
    eot = int(tokens.argmax(-1).max())
    assert eot + 1 < tokens.shape[1]                          # there is padding to drop
    grads = []
    for trim in (False, True):
        m.zero_grad(set_to_none=True)
        out = m.encode_text(tokens, trim=trim)
        (out * torch.linspace(-1, 1, out.shape[1])).sum().backward()
        grads.append((out.detach(), {n: p.grad.clone() for n, p in m.clip.named_parameters() if p.grad is not None}))
    (full, g_full), (trimmed, g_trim) = grads
    torch.testing.assert_close(trimmed, full, atol=1e-5, rtol=1e-4)
    assert set(g_trim) == set(g_full) and "positional_embedding" in g_full
    for name, g in g_full.items():
        torch.testing.assert_close(g_trim[name], g, atol=1e-5, rtol=1e-4, msg=name)
    # positions past every row's end of text get no gradient in either: trimming drops only them
    assert float(g_full["positional_embedding"][eot + 1:].abs().max()) == 0.0
    # descriptions take the same switch
    torch.testing.assert_close(m.encode_descriptions(texts, trim=True), m.encode_descriptions(texts), atol=1e-5, rtol=1e-4)


def test_channels_last_resnet_tower_computes_the_nchw_numbers_bit_for_bit():
    """The default ModifiedResNet tower runs in NHWC (lada/model.py says why); three full-objective
    training steps give the same losses, gradients and weights, bit for bit, as an NCHW copy."""
    torch.manual_seed(0)
    nhwc = LadaModel(ModelConfig(chunk=4))
    assert nhwc._channels_last and nhwc.clip.visual.conv1.weight.is_contiguous(memory_format=torch.channels_last)
    nchw = copy.deepcopy(nhwc)
    nchw._channels_last = False
    nchw.clip.visual.to(memory_format=torch.contiguous_format)
    assert nchw.clip.visual.conv1.weight.is_contiguous()
    opts = [torch.optim.AdamW(m.parameters(), lr=1e-3) for m in (nhwc, nchw)]
    prev = torch.get_num_threads()
    torch.set_num_threads(1)          # the training default; the kernels' blocking is then the same
    try:
        for step in range(3):
            images, instr, p, desc = _batch(nhwc, seed=step)
            ids = {k: torch.as_tensor(v, dtype=torch.long) for k, v in p._asdict().items()}
            S = soft_label_matrix(ids["translation"], ids["rotation"], ids["gripper"], weights=(4, 2, 1))
            losses = []
            for m, opt in zip((nhwc, nchw), opts):
                A = m.action_embedding(m.preprocess(images), m.tokenize(instr))
                loss = (dual_path_contrastive(A, m.encode_descriptions(desc), S, temperature=0.07, lam=1.0)["L_CL"]
                        + imitation_loss(m.primitive_logits(A), ids) + m.predict_actions(A).square().mean())
                opt.zero_grad()
                loss.backward()
                losses.append(loss.detach())
            assert torch.equal(losses[0], losses[1]), step
            for (n, a), b in zip(nhwc.named_parameters(), nchw.parameters()):
                assert (a.grad is None) == (b.grad is None) and (a.grad is None or torch.equal(a.grad, b.grad)), n
            for opt in opts:
                opt.step()
        for (n, a), b in zip(nhwc.state_dict().items(), nchw.state_dict().values()):
            assert torch.equal(a, b), n
        nhwc.eval(), nchw.eval()
        images, instr, _, _ = _batch(nhwc, seed=9)
        with torch.no_grad():
            assert torch.equal(nhwc.action_embedding(nhwc.preprocess(images), nhwc.tokenize(instr)),
                               nchw.action_embedding(nchw.preprocess(images), nchw.tokenize(instr)))
    finally:
        torch.set_num_threads(prev)


def test_vit_tower_keeps_nchw():
    m = LadaModel(ModelConfig(clip_model="lada-tiny", chunk=4))
    assert not m._channels_last
