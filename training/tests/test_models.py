"""Model shapes, masking, the circular phase error, the schedule."""
import numpy as np
import pytest
import torch

from exo_train import data as D
from exo_train.metrics import circ_err, g_to_phase, phase_rmse_pct
from exo_train.models import ARCHS, EMBEDDINGS, PRESETS, Pretrainer, build, preset
from exo_train.train import Schedule, lr_scale_warmup


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("arch", sorted(ARCHS))
def test_shapes_every_preset_and_arch(name, arch):
    if name == "paper" and arch != "tctst":
        pytest.skip("paper-size baselines are exercised by the benchmark")
    cfg = preset(name, arch=arch, n_channels=21, window=100, terrain_head=arch == "tctst")
    m = build(cfg).eval()
    out = m(torch.randn(2, 21, 100))
    g = out[0] if isinstance(out, tuple) else out
    assert g.shape == (2, 3)
    if arch == "tctst":
        assert out[1].shape == (2, 6)


@pytest.mark.parametrize("emb", sorted(EMBEDDINGS))
def test_tctst_embeddings_map_each_channel_to_a_token(emb):
    cfg = preset("tiny", embedding=emb, n_channels=10, window=50)
    m = build(cfg).eval()
    tokens = m.backbone(torch.randn(3, 10, 50))
    assert tokens.shape == (3, 13, cfg.emb_dim)  # 10 sensors + 3 phase-state channels


def test_channel_positional_encoding_scalar_is_the_papers_and_vector_gives_each_token_its_own():
    from exo_train.models import n_params

    sc = build(preset("tiny", n_channels=10, window=50))
    ve = build(preset("tiny", n_channels=10, window=50, channel_pos="vector"))
    e = sc.cfg.emb_dim
    assert sc.backbone.pos.shape == (13, 1) and ve.backbone.pos.shape == (13, e)
    assert n_params(ve) - n_params(sc) == 13 * (e - 1)
    with torch.no_grad():  # distinct vectors per token reach the encoder as they are
        ve.backbone.pos.copy_(torch.randn(13, e))
    x = torch.randn(2, 10, 50)
    bb = ve.backbone.eval()
    want = bb.encoder(bb.embed_tokens(bb.tokens_input(x)))
    torch.testing.assert_close(bb(x), want, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="channel_pos"):
        build(preset("tiny", channel_pos="per-channel"))


def test_paper_preset_is_the_papers_size():
    c = preset("paper")
    assert (c.emb_dim, c.n_heads, c.n_layers, c.latent_dim, c.mlp_ratio) == (384, 8, 8, 128, 4.0)
    e = preset("edge")
    assert (e.emb_dim, e.n_heads, e.n_layers) == (96, 4, 4)
    m = preset("mid")  # Table II's second row
    assert (m.emb_dim, m.n_heads, m.n_layers) == (192, 6, 6)


@pytest.mark.parametrize("ratio", [0.1, 0.3, 0.5])
def test_channel_mask_masks_exactly_round_c_times_ratio_whole_channels(ratio):
    p = Pretrainer(preset("tiny", n_channels=21, window=40), mask_ratio=ratio)
    m = p.make_mask(64, generator=torch.Generator().manual_seed(0))
    per_channel = m.any(dim=2)
    assert (per_channel.sum(dim=1) == round(24 * ratio)).all()
    assert (m.all(dim=2) == per_channel).all()  # whole channels
    # The three G channels (indices 21..23) are maskable too.
    assert per_channel[:, 21:].any()


def test_reconstruction_loss_only_on_masked_channels():
    torch.manual_seed(0)
    p = Pretrainer(preset("tiny", n_channels=6, window=40), mask_ratio=0.34).eval()
    x, g = torch.randn(4, 6, 40), torch.randn(4, 3, 40)
    mask = p.make_mask(4, generator=torch.Generator().manual_seed(1))
    loss, rec = p(x, g, mask)
    z = p.backbone.tokens_input(x, g)
    expected = (((rec - z) ** 2) * mask).sum() / mask.sum()
    assert torch.allclose(loss, expected)
    # The masked channels reach the network as zeros: their values do not change the output.
    x2, g2 = x.clone(), g.clone()
    m_sens, m_g = mask[:, :6, 0], mask[:, 6:, 0]
    x2[m_sens] += 5.0
    g2[m_g] += 5.0
    with torch.no_grad():
        _, rec2 = p(x2, g2, mask)
    assert torch.allclose(rec, rec2, atol=1e-6)


def test_2d_masking_and_feature_target_run():
    p = Pretrainer(preset("tiny", n_channels=6, window=40), masking="2d", target="feature", decoder=False)
    loss, _ = p(torch.randn(2, 6, 40), torch.randn(2, 3, 40))
    assert torch.isfinite(loss)
    m = p.make_mask(200, generator=torch.Generator().manual_seed(0))
    assert abs(float(m.float().mean()) - 0.3) < 0.02


def test_circular_error_hand_cases():
    assert circ_err(0.99, 0.01) == pytest.approx(-0.02)
    assert circ_err(0.01, 0.99) == pytest.approx(0.02)
    assert phase_rmse_pct([0.99], [0.01]) == pytest.approx(2.0)
    assert phase_rmse_pct([0.5], [0.0]) == pytest.approx(50.0)
    assert phase_rmse_pct([0.25, 0.75], [0.25, 0.75]) == 0.0


def test_g_to_phase_normalises_the_pair():
    phi = np.array([0.0, 0.25, 0.6, 0.99])
    g = np.stack([3 * np.cos(2 * np.pi * phi), 3 * np.sin(2 * np.pi * phi), np.ones(4)], axis=1)
    est, rate = g_to_phase(g)
    np.testing.assert_allclose(circ_err(est, phi), 0, atol=1e-12)
    np.testing.assert_allclose(rate, 1)


def test_phase_state_units():
    g = D.phase_state(np.array([0.25], np.float32), np.array([1 / 115], np.float32))
    np.testing.assert_allclose(g[:, 0], [0, 1, 100 / 115], atol=1e-6)


def test_schedule_warmup_plateau_and_floor():
    assert lr_scale_warmup(0, 20) == pytest.approx(0.2)
    assert lr_scale_warmup(10, 20) == pytest.approx(0.6)
    assert lr_scale_warmup(20, 20) == 1.0
    s = Schedule(warmup=2, plateau=2, patience=100)
    s.step(0, 1.0)
    for e in range(1, 40):
        s.step(e, 2.0)
    assert s.decay == pytest.approx(0.1)  # halved repeatedly, floored at 0.1
    s = Schedule(warmup=0, plateau=10, patience=3)
    assert not s.step(0, 1.0)
    assert not s.step(1, 1.5) and not s.step(2, 1.5)
    assert s.step(3, 1.5)  # early stop after `patience` epochs without improvement


def test_subject_splits_are_disjoint_and_cover():
    subs = [f"S{i}" for i in range(10)]
    folds = D.cv_folds(subs, 5)
    tested = []
    for tr, va, te in folds:
        assert (len(tr), len(va), len(te)) == (7, 1, 2)
        assert not (set(tr) & set(va) or set(tr) & set(te) or set(va) & set(te))
        tested += te
    assert sorted(tested) == subs
    folds = D.cv_folds([f"AB{i}" for i in range(8)], 4)
    assert all((len(tr), len(va), len(te)) == (5, 1, 2) for tr, va, te in folds)


def test_detached_terrain_head_leaves_the_phase_path_unchanged():
    import torch
    from torch import nn

    from exo_train.models import TCTST, preset

    def train(head: bool):
        torch.manual_seed(3)
        m = TCTST(preset("tiny", n_channels=4, window=20, terrain_head=head, terrain_detach=True))
        opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
        gen = torch.Generator().manual_seed(1)
        m.train()
        for _ in range(3):
            x = torch.randn(8, 4, 20, generator=gen)
            g = torch.randn(8, 3, generator=gen)
            t = torch.randint(0, 6, (8,), generator=gen)
            out = m(x)
            loss = nn.functional.mse_loss(out[0] if head else out, g)
            if head:
                loss = loss + 0.2 * nn.functional.cross_entropy(out[1], t)
            opt.zero_grad()
            loss.backward()
            if head:
                nn.utils.clip_grad_norm_([p for n, p in m.named_parameters() if not n.startswith("terrain.")], 1.0)
                nn.utils.clip_grad_norm_(m.terrain.parameters(), 1.0)
            else:
                nn.utils.clip_grad_norm_(m.parameters(), 1.0)
            opt.step()
        m.eval()
        with torch.no_grad():
            out = m(torch.ones(2, 4, 20))
        return out[0] if head else out

    assert torch.equal(train(False), train(True))


@pytest.mark.parametrize("emb", sorted(EMBEDDINGS))
def test_the_g_tokens_embedded_once_per_batch_give_the_per_window_values_and_gradients(emb):
    torch.manual_seed(0)
    # float64: the two orders of summation then agree far below float32 rounding.
    m = build(preset("tiny", n_channels=4, window=40, embedding=emb, dropout=0.0)).double()
    bb = m.backbone
    x = torch.randn(6, 4, 40, dtype=torch.float64)

    def per_window(x):  # every window's G tokens (zeros) through the embedding
        return bb.encoder(bb.embed_tokens(bb.tokens_input(x)))

    m.eval()
    with torch.no_grad():
        assert torch.allclose(bb(x), per_window(x), rtol=0, atol=1e-10)
    m.train()
    grads = []
    for f in (bb, per_window):
        m.zero_grad()
        f(x).square().sum().backward()
        grads.append({n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys()
    for n in grads[0]:
        scale = float(grads[1][n].abs().max()) + 1e-30
        assert float((grads[0][n] - grads[1][n]).abs().max()) <= 1e-8 * scale, n


@pytest.mark.parametrize("window", [50, 100, 150])
def test_the_tcn_embeddings_training_form_gives_the_sequential_values_and_gradients(window):
    from exo_train.models import ChannelTCN

    torch.manual_seed(0)
    e = ChannelTCN(window, 16).double()
    x = torch.randn(7, window, dtype=torch.float64)
    grads = []
    for training in (True, False):
        e.train(training)
        e.zero_grad()
        y = e(x)
        y.square().sum().backward()
        grads.append((y.detach(), {n: p.grad.clone() for n, p in e.named_parameters()}))
    (y_fast, g_fast), (y_seq, g_seq) = grads
    assert torch.allclose(y_fast, y_seq, rtol=0, atol=1e-12)
    for n in g_seq:
        assert torch.allclose(g_fast[n], g_seq[n], rtol=1e-10, atol=1e-12), n
