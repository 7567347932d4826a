"""Policy components: Fourier encoder, fusion, Top-K attention, causal masks, decoder, schedules."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (PyTorch's conventional alias)

from geohat_data.policy.config import DiffusionConfig
from geohat_data.policy.decoder import (
    HybridWholeBodyDecoder,
    _topk_mask,
    action_self_mask,
    timestep_block_mask,
    topk_attention,
)
from geohat_data.policy.diffusion import DiffusionSchedules
from geohat_data.policy.fourier import FourierSpatialEncoder, fourier_features
from geohat_data.policy.fusion import GatedFusion, make_fusion


# ------------------------------------------------------------------------------ Fourier encoder
def test_fourier_inputs_are_valid_mean_bands_and_ratio_per_patch() -> None:
    enc = FourierSpatialEncoder(out_dim=16, num_bands=4, hidden_dims=(32,))
    assert enc.in_dim == 3 + 3 * 2 * 4 + 1 == 28
    pm = torch.zeros(1, 126, 126, 3)
    valid = torch.zeros(1, 126, 126, dtype=torch.bool)
    # Patch (0, 0): half its pixels valid at (0.1, 0.2, 0.3), the rest garbage but invalid.
    pm[0, :14, :14] = torch.tensor([9.0, 9.0, 9.0])
    pm[0, :7, :14] = torch.tensor([0.1, 0.2, 0.3])
    valid[0, :7, :14] = True
    # Patch (2, 5) (index 2 * 9 + 5 = 23) fully valid with two values: mean (0.3, 0, 0.5).
    pm[0, 28:42, 70:84] = torch.tensor([0.2, -0.1, 0.5])
    pm[0, 28:35, 70:84] = torch.tensor([0.4, 0.1, 0.5])
    valid[0, 28:42, 70:84] = True
    tokens, ratio = enc(pm, valid)
    assert tokens.shape == (1, 81, 16) and ratio.shape == (1, 81)
    assert ratio[0, 0] == pytest.approx(0.5) and ratio[0, 23] == pytest.approx(1.0)
    assert ratio.sum() == pytest.approx(1.5)
    from geohat_data.geometry import patch_statistics

    mean, _ = patch_statistics(pm, valid)
    inputs = enc.patch_inputs(mean, ratio)
    p = torch.tensor([0.1, 0.2, 0.3])
    expected0 = torch.cat(
        [p]
        + [torch.sin(2**k * math.pi * p) for k in range(4)]
        + [torch.cos(2**k * math.pi * p) for k in range(4)]
        + [torch.tensor([0.5])]
    )
    torch.testing.assert_close(inputs[0, 0], expected0)
    torch.testing.assert_close(inputs[0, 23, :3], torch.tensor([0.3, 0.0, 0.5]))
    # A patch with no valid pixel sees p = 0, v = 0 whatever its stored coordinates.
    assert torch.all(inputs[0, 1, :3] == 0) and inputs[0, 1, -1] == 0
    torch.testing.assert_close(tokens, enc.mlp(inputs))


def test_fourier_features_shape_and_zero_bands() -> None:
    p = torch.randn(2, 5, 3)
    assert fourier_features(p, 4).shape == (2, 5, 24)
    assert fourier_features(p, 0).shape == (2, 5, 0)


def test_fourier_encoder_at_the_papers_sizes_is_about_1_4m_parameters() -> None:
    enc = FourierSpatialEncoder(out_dim=512, num_bands=4, hidden_dims=(768, 1024))
    n = sum(p.numel() for p in enc.parameters())
    assert n == 28 * 768 + 768 + 768 * 1024 + 1024 + 1024 * 512 + 512
    print(f"Fourier encoder at d=512, B=4, hidden (768, 1024): {n:,} parameters (paper: ~1.4M)")
    assert 1.2e6 < n < 1.6e6


# ------------------------------------------------------------------------------------- fusion
def test_gate_has_2d_plus_2_parameters_and_follows_the_papers_equation() -> None:
    d = 512
    gate = GatedFusion(d)
    assert sum(p.numel() for p in gate.parameters()) == 2 * d + 2
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        gate.gate.weight.normal_(generator=g)
        gate.gate.bias.fill_(0.3)
    fs, fg = torch.randn(2, 7, d, generator=g), torch.randn(2, 7, d, generator=g)
    v = torch.rand(2, 7, generator=g)
    w, b = gate.gate.weight[0], gate.gate.bias[0]
    gamma = torch.sigmoid(fs @ w[:d] + fg @ w[d : 2 * d] + v * w[2 * d] + b)
    fused, key_valid = gate(fs, fg, v)
    torch.testing.assert_close(gate.gamma(fs, fg, v), gamma)
    torch.testing.assert_close(fused, fs + gamma[..., None] * fg)
    assert key_valid.shape == (2, 7) and key_valid.all()
    # The validity input matters: the same features with v = 0 vs 1 gate differently.
    assert not torch.allclose(
        gate.gamma(fs, fg, torch.zeros_like(v)), gate.gamma(fs, fg, torch.ones_like(v))
    )


def test_other_fusion_modes() -> None:
    fs, fg = torch.randn(3, 5, 8), torch.randn(3, 5, 8)
    v = torch.tensor([[0.0, 0.5, 1.0, 0.0, 0.2]]).expand(3, 5)
    out, kv = make_fusion("addition", 8)(fs, fg, v)
    torch.testing.assert_close(out, fs + fg)
    assert kv.all()
    out, kv = make_fusion("concatenation", 8)(fs, fg, v)
    assert out.shape == (3, 10, 8)
    torch.testing.assert_close(out[:, :5], fs)
    torch.testing.assert_close(out[:, 5:], fg)
    # Geometric tokens of patches without valid depth are not keys.
    assert kv[0].tolist() == [True] * 5 + [False, True, True, False, True]
    out, kv = make_fusion("none", 8)(fs, None, None)
    assert out is fs and kv.all()
    for mode in ("addition", "concatenation", "none"):
        assert sum(p.numel() for p in make_fusion(mode, 8).parameters()) == 0
    with pytest.raises(ValueError, match="fusion mode"):
        make_fusion("film", 8)


# --------------------------------------------------------------------------- Top-K attention
def gather_topk_reference(q, k, v, top_k, key_valid=None):
    """Paper eqs. 8-9 literally: per query, gather its top-K keys, softmax over them."""
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
    if key_valid is not None:
        scores = scores.masked_fill(~key_valid[:, None, None, :], float("-inf"))
    vals, idx = scores.topk(top_k, dim=-1)  # (B, h, Q, K)
    weights = torch.softmax(vals, dim=-1)
    B, h, Q, _ = q.shape
    v_sel = torch.gather(
        v[:, :, None].expand(B, h, Q, *v.shape[-2:]),
        3,
        idx[..., None].expand(*idx.shape, v.shape[-1]),
    )  # (B, h, Q, K, dh)
    return (weights[..., None] * v_sel).sum(dim=-2)


def test_topk_attention_equals_the_gather_reference() -> None:
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 6, 8, generator=g) for _ in range(3))
    k, v = torch.randn(2, 3, 40, 8, generator=g), torch.randn(2, 3, 40, 8, generator=g)
    for top_k in (1, 7, 16):
        torch.testing.assert_close(
            topk_attention(q, k, v, top_k), gather_topk_reference(q, k, v, top_k)
        )
    # With key validity: the reference and ours only ever pick valid keys.
    key_valid = torch.rand(2, 40, generator=g) > 0.3
    out = topk_attention(q, k, v, 7, key_valid)
    torch.testing.assert_close(out, gather_topk_reference(q, k, v, 7, key_valid))
    # Different queries really select different key sets (it is not a shared selection).
    scores = q @ k.transpose(-2, -1)
    sets = {tuple(sorted(scores[0, 0, i].topk(7).indices.tolist())) for i in range(6)}
    assert len(sets) > 1
    # And a top-K result differs from full attention.
    assert not torch.allclose(topk_attention(q, k, v, 7), topk_attention(q, k, v, None))


def test_topk_attention_is_full_attention_when_k_covers_all_keys() -> None:
    g = torch.Generator().manual_seed(1)
    q = torch.randn(2, 4, 5, 8, generator=g)
    k, v = torch.randn(2, 4, 30, 8, generator=g), torch.randn(2, 4, 30, 8, generator=g)
    full = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(8), dim=-1) @ v
    for top_k in (None, 30, 64):
        torch.testing.assert_close(topk_attention(q, k, v, top_k), full)
    valid = torch.ones(2, 30, dtype=torch.bool)
    valid[:, 20:] = False
    masked_full = (
        torch.softmax(q @ k[:, :, :20].transpose(-2, -1) / math.sqrt(8), dim=-1) @ v[:, :, :20]
    )
    torch.testing.assert_close(topk_attention(q, k, v, 64, valid), masked_full)
    # K larger than the valid keys but smaller than all keys: only valid ones are used.
    torch.testing.assert_close(topk_attention(q, k, v, 25, valid), masked_full)


def test_topk_mask_of_the_cpu_path_equals_torch_topk() -> None:
    g = torch.Generator().manual_seed(3)
    scores = torch.randn(3, 4, 32, 162, generator=g)
    scores[0, :, :, 100:] = float("-inf")  # invalid keys, as topk_attention masks them
    for top_k in (1, 64, 161):
        idx = scores.topk(top_k, dim=-1, sorted=False).indices
        ref = torch.zeros_like(scores, dtype=torch.bool).scatter_(-1, idx, True)
        ours = _topk_mask(scores, top_k)
        finite = torch.isfinite(scores)
        # Where a row has fewer valid keys than top_k both pick -inf ones (masked afterwards):
        # compare on the valid keys, and the count on rows with enough of them.
        assert torch.equal(ours & finite, ref & finite)
        assert (ours[1:].sum(-1) == top_k).all()
    # Ties at the k-th value keep every tied key.
    tied = torch.tensor([[3.0, 1.0, 2.0, 2.0, 0.0]])
    assert _topk_mask(tied, 2).tolist() == [[True, False, True, True, False]]


def test_topk_attention_gradients_match_the_gather_reference() -> None:
    g = torch.Generator().manual_seed(2)
    q = torch.randn(1, 2, 4, 8, generator=g, requires_grad=True)
    k = torch.randn(1, 2, 20, 8, generator=g, requires_grad=True)
    v = torch.randn(1, 2, 20, 8, generator=g, requires_grad=True)
    grads = []
    for fn in (topk_attention, gather_topk_reference):
        out = fn(q, k, v, 5)
        (gq, gk, gv) = torch.autograd.grad(out.square().sum(), (q, k, v))
        grads.append((gq, gk, gv))
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b)


# ------------------------------------------------------------------------------- causal masks
def test_hybrid_mask_equals_the_papers_formula() -> None:
    h = 16
    mask = action_self_mask("hybrid", h)
    L = 2 * h
    expected = torch.tensor(
        [[math.ceil(i / 2) >= math.ceil(j / 2) for j in range(1, L + 1)] for i in range(1, L + 1)]
    )
    assert mask.shape == (L, L) and mask.dtype == torch.bool
    assert torch.equal(mask, expected)
    # a_1 and b_1 see each other; a_1 does not see a_2 or b_2; b_2 sees a_1, b_1, a_2.
    assert mask[0, 1] and mask[1, 0] and not mask[0, 2] and not mask[0, 3]
    assert mask[3, :4].all() and not mask[3, 4:].any()


def test_ablation_masks() -> None:
    single = action_self_mask("single_stream", 5)
    assert torch.equal(single, torch.tril(torch.ones(5, 5, dtype=torch.bool)))
    ordered = action_self_mask("ordered_stream", 4)
    # [b_1, a_1, b_2, a_2, ...] strictly causal: a_i sees b_i, b_i does not see a_i.
    assert torch.equal(ordered, torch.tril(torch.ones(8, 8, dtype=torch.bool)))
    assert torch.equal(
        timestep_block_mask(3, 3),
        torch.kron(
            torch.tril(torch.ones(3, 3, dtype=torch.bool)), torch.ones(3, 3, dtype=torch.bool)
        ),
    )


# ------------------------------------------------------------------------------------ decoder
def make_decoder(rep: str, top_k: int | None = 8) -> HybridWholeBodyDecoder:
    torch.manual_seed(0)
    dec = HybridWholeBodyDecoder(
        32,
        11,
        2,
        31,
        16,
        num_blocks=2,
        num_heads=4,
        top_k=top_k,
        representation=rep,
        state_hidden_dim=64,
        timestep_freq_dim=32,
    )
    # Zero-initialized heads and modulations would hide wiring mistakes: perturb everything.
    with torch.no_grad():
        for p in dec.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    return dec.eval()


@pytest.mark.parametrize("rep", ["hybrid", "single_stream", "ordered_stream"])
def test_decoder_shapes_and_temporal_causality(rep: str) -> None:
    dec = make_decoder(rep)
    assert dec.num_tokens == (16 if rep == "single_stream" else 32)
    g = torch.Generator().manual_seed(0)
    arm, base = torch.randn(3, 16, 11, generator=g), torch.randn(3, 16, 2, generator=g)
    visual, state = torch.randn(3, 20, 32, generator=g), torch.randn(3, 31, generator=g)
    t = torch.tensor([0, 50, 99])
    out_arm, out_base = dec(arm, base, t, visual, None, state)
    assert out_arm.shape == (3, 16, 11) and out_base.shape == (3, 16, 2)
    # Changing the noisy actions of step 10 onward never changes the predictions before step 10.
    arm2, base2 = arm.clone(), base.clone()
    arm2[:, 10:] += 1.0
    base2[:, 10:] -= 1.0
    a2, b2 = dec(arm2, base2, t, visual, None, state)
    torch.testing.assert_close(a2[:, :10], out_arm[:, :10])
    torch.testing.assert_close(b2[:, :10], out_base[:, :10])
    assert not torch.allclose(a2[:, 10:], out_arm[:, 10:])
    # Within a step: in hybrid the base token sees the arm token of its step (and vice versa);
    # in ordered_stream the base at step i does not see the arm at step i.
    arm3 = arm.clone()
    arm3[:, 4] += 1.0
    _, b3 = dec(arm3, base, t, visual, None, state)
    base_sees_arm = not torch.allclose(b3[:, 4], out_base[:, 4])
    assert base_sees_arm == (rep != "ordered_stream")
    # The condition is used: diffusion step and state both change the output.
    assert not torch.allclose(dec(arm, base, t.flip(0), visual, None, state)[0], out_arm)
    assert not torch.allclose(dec(arm, base, t, visual, None, state + 1)[0], out_arm)


def test_decoder_prepare_then_denoise_equals_forward_and_respects_key_validity() -> None:
    dec = make_decoder("hybrid", top_k=4)
    g = torch.Generator().manual_seed(1)
    arm, base = torch.randn(2, 16, 11, generator=g), torch.randn(2, 16, 2, generator=g)
    visual, state = torch.randn(2, 12, 32, generator=g), torch.randn(2, 31, generator=g)
    key_valid = torch.ones(2, 12, dtype=torch.bool)
    key_valid[:, 6:] = False
    t = torch.tensor([3, 70])
    ctx = dec.prepare(visual, key_valid, state)
    a1, b1 = dec.denoise(arm, base, t, ctx)
    a2, b2 = dec(arm, base, t, visual, key_valid, state)
    torch.testing.assert_close(a1, a2)
    # Invalid visual tokens have no influence at all.
    visual2 = visual.clone()
    visual2[:, 6:] = torch.randn(2, 6, 32, generator=g) * 10
    a3, _ = dec(arm, base, t, visual2, key_valid, state)
    torch.testing.assert_close(a3, a1)
    with pytest.raises(ValueError, match="16 steps"):
        dec(arm[:, :8], base[:, :8], t, visual, None, state)


def test_decoder_at_the_papers_sizes_has_about_190m_parameters() -> None:
    with torch.device("meta"):
        dec = HybridWholeBodyDecoder(512, 11, 2, 31, 16)
    n = sum(p.numel() for p in dec.parameters())
    per_block = sum(p.numel() for p in dec.blocks[0].parameters())
    print(f"decoder at d=512, 24 blocks: {n:,} parameters ({per_block:,} per block)")
    assert 7.5e6 < per_block < 8.3e6
    assert 180e6 < n < 200e6


# ----------------------------------------------------------------------------------- diffusion
def test_schedules_are_the_papers() -> None:
    sched = DiffusionSchedules(DiffusionConfig())
    assert sched.inference_timesteps == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
    cfg = sched.train_scheduler.config
    assert (cfg.num_train_timesteps, cfg.beta_schedule, cfg.prediction_type, cfg.clip_sample) == (
        100,
        "squaredcos_cap_v2",
        "sample",
        True,
    )
    # Squared-cosine: abar_t = f(t) / f(0), f(t) = cos^2(((t / T) + 0.008) / 1.008 * pi / 2).
    f = lambda t: math.cos((t / 100 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    abar = sched.train_scheduler.alphas_cumprod
    assert abar[49].item() == pytest.approx(f(50) / f(0), rel=1e-4)
    x0, noise = torch.full((1, 4), 0.5), torch.ones(1, 4)
    xt = sched.add_noise(x0, noise, torch.tensor([49]))
    torch.testing.assert_close(xt, abar[49].sqrt() * x0 + (1 - abar[49]).sqrt() * noise)


def test_ddim_with_a_perfect_x0_predictor_lands_on_x0_and_clips() -> None:
    sched = DiffusionSchedules(DiffusionConfig())
    target = torch.tensor([[0.3, -0.7, 0.9]])
    x = torch.randn(1, 3, generator=torch.Generator().manual_seed(0))
    for t in sched.inference_timesteps:
        x = sched.step(target, t, x)
    torch.testing.assert_close(x, target)
    # Predictions outside [-1, 1] are clipped (actions are normalized to that range).
    x = torch.randn(1, 3)
    for t in sched.inference_timesteps:
        x = sched.step(torch.full((1, 3), 3.0), t, x)
    torch.testing.assert_close(x, torch.ones(1, 3))
    assert F.mse_loss(x, torch.ones(1, 3)) == 0
