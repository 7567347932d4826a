"""GeoHATPolicy end to end on real GeoHATDataset batches: loss, sampling, caching, ablations."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from geohat_data.dataset import GeoHATDataset
from geohat_data.embodiment import Embodiment
from geohat_data.policy import GeoHATPolicy, PolicyConfig
from geohat_data.store.writer import EpisodeWriter
from geohat_data.synthetic import synthetic_episode
from geohat_data.training.config import load_train_config

torch.set_num_threads(1)

CAMERAS = {"head": {"height": 128, "width": 128}, "wrist": {"height": 128, "width": 128}}
OBS_KEYS = ("rgb", "pointmap", "pointmap_valid", "state")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    emb = Embodiment.load("fetch_mshab")
    path = tmp_path_factory.mktemp("policy") / "demo.zarr"
    with EpisodeWriter(path, embodiment=emb, cameras=CAMERAS, task="t", source="synthetic") as w:
        # 10 steps < horizon 16: windows near the end are padded.
        for i, n in enumerate((30, 10, 24)):
            ep = synthetic_episode(emb, n, seed=i)
            # Smooth per-episode trajectories, as demonstrations are (synthetic_episode's are
            # i.i.d. noise, which no policy should fit in a few hundred steps).
            t = np.arange(n, dtype=np.float32)[:, None]
            dims = np.arange(emb.action_dim, dtype=np.float32)[None]
            ep.action[:] = 0.8 * np.sin(0.15 * t * (1 + dims / 13) + dims + 2.0 * i)
            w.append(ep)
    return path


@pytest.fixture(scope="module")
def dataset(store: Path) -> GeoHATDataset:
    return GeoHATDataset(store, split="all", horizon=16, random_crop=False)


@pytest.fixture(scope="module")
def batch(dataset: GeoHATDataset) -> dict[str, Any]:
    # Windows at the end of episodes (padded) and in the middle.
    idx = [0, 5, 25, 29, 30, 39, 45, 60]
    return dataset.get_batch(idx)


def model_cfg(config: str, **overrides: Any) -> PolicyConfig:
    return PolicyConfig.from_dict(load_train_config(config, overrides)["model"])


def tiny_cfg(**overrides: Any) -> PolicyConfig:
    return model_cfg("geohat_cpu_tiny", **overrides)


def make_policy(
    dataset: GeoHATDataset, cfg: PolicyConfig | None = None, seed: int = 0, aux_dim: int = 0
) -> GeoHATPolicy:
    torch.manual_seed(seed)
    return GeoHATPolicy(
        cfg or tiny_cfg(),
        dataset.embodiment.state_dim,
        len(dataset.arm_dims),
        len(dataset.base_dims),
        camera_names=tuple(dataset.cameras),
        horizon=dataset.horizon,
        aux_dim=aux_dim,
    )


def obs_of(batch: dict[str, Any]) -> dict[str, Any]:
    return {k: batch[k] for k in OBS_KEYS}


def loss_with_seed(
    policy: GeoHATPolicy, batch: dict[str, Any], seed: int = 0
) -> dict[str, torch.Tensor]:
    return policy.compute_loss(batch, generator=torch.Generator().manual_seed(seed))


def test_loss_on_a_dataset_batch(dataset: GeoHATDataset, batch: dict[str, Any]) -> None:
    assert batch["is_pad"].any() and not batch["is_pad"].all()
    policy = make_policy(dataset)
    out = loss_with_seed(policy, batch)
    assert set(out) == {"loss", "loss_arm", "loss_base"}
    assert all(v.ndim == 0 and torch.isfinite(v) for v in out.values())
    torch.testing.assert_close(out["loss"], out["loss_arm"] + out["loss_base"])
    out["loss"].backward()
    # Backward reaches every trainable parameter; at init (DiT's zero output heads and AdaLN
    # modulations) only the heads and the modulations receive non-zero gradients.
    missing = [n for n, p in policy.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    assert policy.decoder.arm_out.weight.grad.abs().sum() > 0
    assert policy.decoder.base_out.weight.grad.abs().sum() > 0
    # At init the prediction is 0 whatever the noise; perturbed, the loss depends on it: the
    # same generator seed gives the same noise and steps, another seed another loss.
    with torch.no_grad():
        for p in policy.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    ref = loss_with_seed(policy, batch)["loss"]
    torch.testing.assert_close(loss_with_seed(policy, batch)["loss"], ref)
    assert not torch.allclose(loss_with_seed(policy, batch, 1)["loss"], ref)


def test_padded_steps_do_not_count(dataset: GeoHATDataset, batch: dict[str, Any]) -> None:
    policy = make_policy(dataset)
    # Non-zero output heads, so the prediction depends on its inputs.
    with torch.no_grad():
        for p in policy.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    ref = loss_with_seed(policy, batch)
    pad = batch["is_pad"][..., None]
    changed = dict(batch)
    changed["action_arm"] = torch.where(
        pad, torch.full_like(batch["action_arm"], 0.9), batch["action_arm"]
    )
    changed["action_base"] = torch.where(
        pad, torch.full_like(batch["action_base"], -0.9), batch["action_base"]
    )
    out = loss_with_seed(policy, changed)
    # The noisy inputs of padded steps changed, and causal attention keeps them from affecting
    # earlier (real) steps, so the loss over real steps is identical.
    torch.testing.assert_close(out["loss_arm"], ref["loss_arm"])
    torch.testing.assert_close(out["loss_base"], ref["loss_base"])
    real = dict(batch)
    real["action_arm"] = torch.where(pad, batch["action_arm"], batch["action_arm"] * 0.5)
    assert not torch.allclose(loss_with_seed(policy, real)["loss_arm"], ref["loss_arm"])


def test_rgb_uint8_and_float_are_the_same_input(
    store: Path, dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    as_float = GeoHATDataset(store, split="all", horizon=16, random_crop=False, rgb_dtype="float32")
    fbatch = as_float.get_batch([0, 5, 25, 29, 30, 39, 45, 60])
    assert (
        fbatch["rgb"]["head"].dtype == torch.float32 and batch["rgb"]["head"].dtype == torch.uint8
    )
    policy = make_policy(dataset)
    torch.testing.assert_close(
        loss_with_seed(policy, fbatch)["loss"], loss_with_seed(policy, batch)["loss"]
    )
    # ImageNet normalization happens inside: a raw image in [0, 1] gives mean ~ -mean/std.
    x = policy._normalized_rgb(torch.zeros(1, 3, 14, 14, dtype=torch.uint8))
    torch.testing.assert_close(
        x[0, :, 0, 0], -torch.tensor([0.485, 0.456, 0.406]) / torch.tensor([0.229, 0.224, 0.225])
    )


def test_predict_action_shapes_determinism_and_cache_equivalence(
    dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    policy = make_policy(dataset)
    with torch.no_grad():
        for p in policy.decoder.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    policy.eval()
    obs = obs_of(batch)
    calls = []
    handle = policy.backbone.register_forward_hook(lambda *a: calls.append(1))
    cached = policy.predict_action(obs, generator=torch.Generator().manual_seed(7))
    n_cached = len(calls)
    recomputed = policy.predict_action(obs, generator=torch.Generator().manual_seed(7), cache=False)
    n_recomputed = len(calls) - n_cached
    handle.remove()
    B = batch["state"].shape[0]
    assert cached["action_arm"].shape == (B, 16, 11) and cached["action_base"].shape == (B, 16, 2)
    assert cached["action_arm"].dtype == torch.float32
    assert (n_cached, n_recomputed) == (1, 10)
    torch.testing.assert_close(cached["action_arm"], recomputed["action_arm"], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(
        cached["action_base"], recomputed["action_base"], atol=1e-6, rtol=1e-5
    )
    # Clipped x0 predictions keep actions inside the normalized range.
    assert cached["action_arm"].abs().max() <= 1.0 + 1e-6
    other = policy.predict_action(obs, generator=torch.Generator().manual_seed(8))
    assert not torch.allclose(other["action_arm"], cached["action_arm"])
    # noise_scale 0 starts every chunk from zero: one chunk per observation whatever the draws;
    # another scale gives another chunk from the same draws.
    zero = [
        policy.predict_action(obs, generator=torch.Generator().manual_seed(k), noise_scale=0.0)
        for k in (7, 8)
    ]
    torch.testing.assert_close(zero[0]["action_arm"], zero[1]["action_arm"])
    torch.testing.assert_close(zero[0]["action_base"], zero[1]["action_base"])
    assert not torch.allclose(zero[0]["action_arm"], cached["action_arm"])
    half = policy.predict_action(obs, generator=torch.Generator().manual_seed(7), noise_scale=0.5)
    assert not torch.allclose(half["action_arm"], cached["action_arm"])


def test_geometry_is_used_only_when_configured(
    dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    moved = dict(batch)
    moved["pointmap"] = {k: v + 0.05 for k, v in batch["pointmap"].items()}
    for geometry, should_change in (("pointmap", True), ("none", False)):
        policy = make_policy(dataset, tiny_cfg(**{"model.geometry.input": geometry}))
        with torch.no_grad():
            for p in policy.decoder.parameters():
                p.add_(torch.randn_like(p) * 0.05)
        a = loss_with_seed(policy, batch)["loss"]
        b = loss_with_seed(policy, moved)["loss"]
        assert (not torch.allclose(a, b)) == should_change, geometry
    assert make_policy(dataset, tiny_cfg(**{"model.geometry.input": "none"})).fourier is None


@pytest.mark.parametrize(
    "overrides",
    [
        {"model.fusion": "addition"},
        {"model.fusion": "concatenation"},
        {"model.decoder.top_k": None},
        {"model.decoder.top_k": 4},
        {"model.decoder.action_representation": "single_stream"},
        {"model.decoder.action_representation": "ordered_stream"},
        {"model.camera_embedding": False, "model.diffusion.prediction_type": "epsilon"},
    ],
    ids=lambda o: ",".join(f"{k.split('.')[-1]}={v}" for k, v in o.items()),
)
def test_ablation_switches_train_and_sample(
    dataset: GeoHATDataset, batch: dict[str, Any], overrides: dict[str, Any]
) -> None:
    policy = make_policy(dataset, tiny_cfg(**overrides))
    out = loss_with_seed(policy, batch)
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    policy.eval()
    acts = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0))
    assert acts["action_arm"].shape == (8, 16, 11) and acts["action_base"].shape == (8, 16, 2)
    assert torch.isfinite(acts["action_arm"]).all()


def test_concatenation_doubles_the_visual_tokens(
    dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    gated = make_policy(dataset).encode_observation(batch)[0]
    concat = make_policy(dataset, tiny_cfg(**{"model.fusion": "concatenation"})).encode_observation(
        batch
    )[0]
    assert gated.shape == (8, 2 * 81, 64) and concat.shape == (8, 2 * 162, 64)


def test_bad_observations_name_the_key(dataset: GeoHATDataset, batch: dict[str, Any]) -> None:
    policy = make_policy(dataset)
    obs = obs_of(batch)
    no_wrist = {**obs, "rgb": {"head": obs["rgb"]["head"]}}
    with pytest.raises(ValueError, match="observation\\['rgb'\\] has no camera 'wrist'"):
        policy.predict_action(no_wrist)
    channels_last = {**obs, "rgb": {k: v.permute(0, 2, 3, 1) for k, v in obs["rgb"].items()}}
    with pytest.raises(ValueError, match="channels-first"):
        policy.predict_action(channels_last)
    with pytest.raises(ValueError, match="state must be \\(B, 31\\)"):
        policy.predict_action({**obs, "state": obs["state"][:, :30]})
    with pytest.raises(ValueError, match="action_arm"):
        policy.compute_loss({**batch, "action_arm": batch["action_arm"][:, :8]})


def test_init_args_rebuild_the_same_policy(dataset: GeoHATDataset, batch: dict[str, Any]) -> None:
    policy = make_policy(dataset).eval()
    rebuilt = GeoHATPolicy.from_init_args(copy.deepcopy(policy.init_args()), load_pretrained=False)
    rebuilt.load_state_dict(policy.state_dict(), strict=True)
    rebuilt.eval()
    a = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(3))
    b = rebuilt.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a["action_arm"], b["action_arm"])


def test_paper_config_instantiates_and_reports_parameter_counts() -> None:
    cfg = PolicyConfig.from_dict(load_train_config("geohat_paper")["model"])
    with torch.device("meta"):
        policy = GeoHATPolicy(cfg, 31, 11, 2)
    counts = policy.parameter_counts()
    print("\nGeoHAT paper config parameter counts:")
    for k, v in counts.items():
        print(f"  {k:>14}: {v:>12,} ({v / 1e6:.2f}M)")
    assert counts["backbone"] == 86_580_480  # DINOv2 ViT-B/14 as released
    assert counts["lora"] == 12 * (16 * (768 + 3 * 768) + 16 * (768 + 768))
    assert counts["fusion"] == 2 * 512 + 2
    assert counts["visual_proj"] == 768 * 512 + 512
    assert 1.2e6 < counts["fourier"] < 1.6e6  # paper: ~1.4M
    assert 180e6 < counts["decoder"] < 200e6  # paper-sized decoder: ~190M
    assert counts["trainable"] == counts["total"] - counts["backbone"]


def test_fast_config_has_36_tokens_per_view_and_keeps_the_components(
    dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    cfg = model_cfg("geohat_cpu_fast")
    policy = make_policy(dataset, cfg)
    tokens, key_valid = policy.encode_observation(batch)
    # 126 px / 21 px patches = 6 x 6 per view, the same field of view as tiny's 9 x 9.
    assert tokens.shape == (8, 2 * 36, 64) and key_valid.shape == (8, 72)
    assert policy.fourier is not None and cfg.fusion == "gated"
    assert cfg.decoder.action_representation == "hybrid" and cfg.decoder.top_k == 32 < 72
    tiny = make_policy(dataset).parameter_counts()
    assert policy.parameter_counts()["backbone"] < tiny["backbone"]


@pytest.mark.parametrize("config", ["geohat_cpu_tiny", "geohat_cpu_fast"])
def test_cpu_configs_overfit_a_fixed_batch(
    dataset: GeoHATDataset, batch: dict[str, Any], config: str
) -> None:
    policy = make_policy(dataset, model_cfg(config))
    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=3e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(200):
        loss = policy.compute_loss(batch, generator=gen)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    print(f"\n{config} overfit: loss {first:.4f} -> {last:.5f} ({first / last:.0f}x) in 200 steps")
    assert last < first / 10
    # And sampling reproduces the memorized chunks.
    policy.eval()
    acts = policy.predict_action(obs_of(batch), generator=torch.Generator().manual_seed(0))
    real = ~batch["is_pad"]
    err_arm = (acts["action_arm"] - batch["action_arm"]).abs()[real].mean()
    spread = (batch["action_arm"] - batch["action_arm"][real].mean(0)).abs()[real].mean()
    assert err_arm < 0.5 * spread


def _aux_batch(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch with a 2-dim target a policy can only get from its images: each sample's mean
    red and blue of the head view, spread over [-1, 1]."""
    rgb = batch["rgb"]["head"].float() / 255.0
    means = rgb[:, [0, 2]].mean(dim=(2, 3))
    lo, hi = means.min(0).values, means.max(0).values
    return {**batch, "aux_target": 2 * (means - lo) / (hi - lo).clamp(min=1e-6) - 1}


@pytest.mark.parametrize("feed", [False, True])
def test_auxiliary_head_trains_on_its_targets_and_feeds_the_decoder_when_asked(
    dataset: GeoHATDataset, batch: dict[str, Any], feed: bool
) -> None:
    """With aux targets the loss adds weight x the head's MSE, which training drives down; the
    prediction conditions the decoder only with feed_decoder, and a batch without targets is
    refused by name."""
    cfg = tiny_cfg(**{"model.auxiliary.weight": 0.5, "model.auxiliary.feed_decoder": feed})
    policy = make_policy(dataset, cfg, aux_dim=2)
    aux_batch = _aux_batch(batch)
    out = loss_with_seed(policy, aux_batch)
    torch.testing.assert_close(
        out["loss"], out["loss_arm"] + out["loss_base"] + 0.5 * out["loss_aux"]
    )
    with pytest.raises(ValueError, match="aux_target"):
        policy.compute_loss(batch)
    assert policy.predict_aux(obs_of(batch)).shape == (len(batch["state"]), 2)
    state_in = policy.decoder.state_embed[0].in_features
    assert state_in == dataset.embodiment.state_dim + (2 if feed else 0)

    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=3e-3, weight_decay=0.0)
    first = None
    for step in range(60):
        out = policy.compute_loss(aux_batch)
        first = out["loss_aux"].item() if step == 0 else first
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    assert out["loss_aux"].item() < first / 3, (first, out["loss_aux"].item())

    # The head's weights change the sampled actions only when its prediction is fed (checked
    # after training: the decoder's zero-initialized output layer predicts 0 for any input).
    policy.eval()
    gen = lambda: torch.Generator().manual_seed(5)  # noqa: E731
    before = policy.predict_action(obs_of(batch), generator=gen())["action_arm"]
    with torch.no_grad():
        policy.aux_head.mlp[-1].bias.add_(3.0)
    after = policy.predict_action(obs_of(batch), generator=gen())["action_arm"]
    assert before.abs().max() > 0
    assert torch.equal(before, after) != feed
    # Fed or not, a prediction returns what the head predicts (evaluate scores it in rollouts).
    predicted = policy.predict_action(obs_of(batch), generator=gen())["aux"]
    assert torch.allclose(predicted, policy.predict_aux(obs_of(batch)), atol=1e-6)

    rebuilt = GeoHATPolicy.from_init_args(copy.deepcopy(policy.init_args()))
    assert rebuilt.aux_dim == 2 and rebuilt.feeds_aux == feed
    rebuilt.load_state_dict(policy.state_dict(), strict=True)


def test_teacher_forcing_conditions_training_steps_on_the_recorded_targets(
    dataset: GeoHATDataset, batch: dict[str, Any]
) -> None:
    """With teacher forcing the decoder of a training step sees the recorded targets (the
    head's weights leave the diffusion loss unchanged), while eval mode, as in validation and
    inference, conditions it on the prediction."""
    cfg = tiny_cfg(
        **{"model.auxiliary.feed_decoder": True, "model.auxiliary.teacher_forcing": True}
    )
    policy = make_policy(dataset, cfg, aux_dim=2)
    with torch.no_grad():  # a decoder whose output depends on its condition (zero-init: not)
        policy.decoder.final_adaln[-1].weight.normal_(0, 0.5)
        for out in (policy.decoder.arm_out, policy.decoder.base_out):
            out.weight.normal_(0, 0.5)
    aux_batch = _aux_batch(batch)

    def diffusion_loss() -> float:
        return loss_with_seed(policy, aux_batch)["loss_arm"].item()

    policy.train()
    before = diffusion_loss()
    policy.eval()
    before_eval = diffusion_loss()
    with torch.no_grad():
        policy.aux_head.mlp[-1].bias.add_(3.0)
    policy.train()
    assert diffusion_loss() == before
    policy.eval()
    assert diffusion_loss() != before_eval
    with pytest.raises(ValueError, match=r"aux_target must be \(B, 2\)"):
        policy.compute_loss({**aux_batch, "aux_target": aux_batch["aux_target"][:, :1]})
