"""MS-HAB's released RL experts (PPO for open / close, SAC for pick / place), rebuilt in torch.

The networks reproduce MS-HAB's agents (github.com/arth-shukla/mshab) layer for layer, with the
same parameter names, so `torch.load(policy.pt)["agent"]` loads into them strictly. The
checkpoints are `mshab_checkpoints/rl/{task}/{subtask}/{target}/{policy.pt, config.yml}` from the
hub repo arth-shukla/mshab_checkpoints.

Inputs (both agents): `pixels[<camera>_depth]` float32 millimetres (B, 3, 1, 128, 128) = batch,
3 stacked frames (oldest first), channel, H, W; `state` float32 (B, 42) (see `experts.mshab_inputs`).
Output: the 13-dim `pd_joint_delta_pos` action.

- PPO: NatureCNN per camera on `1 - tanh(depth_mm / 1000)`, features [head, hand, state];
  deterministic action = the raw actor mean (may leave [-1, 1]).
- SAC: conv encoder per camera on raw mm, cameras in alphabetical order [hand, head];
  deterministic action = tanh(mu).

`load_mshab_expert(path)` gives an `MSHABExpert` implementing the `Expert` protocol on raw env
observations (it keeps the frame stacks itself).
"""

from __future__ import annotations

import contextlib
import hashlib
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch import nn

from geohat_data.arrays import to_numpy
from geohat_data.sim.experts.mshab_inputs import (
    MSHAB_CAMERAS,
    MSHAB_FRAME_STACK,
    MSHAB_STATE_DIM,
    FrameStack,
    depth_frames,
    mshab_state,
    pixel_key,
)

MSHAB_ACTION_DIM = 13
MSHAB_IMAGE_SIZE = (128, 128)
HUB_REPO = "arth-shukla/mshab_checkpoints"
_HUB_HINT = (
    f"released checkpoints come from the hub repo {HUB_REPO}: download them on a machine with "
    "internet and pass the folder (mshab_checkpoints/rl/<task>/<subtask>/<target>/ with "
    "policy.pt and config.yml)"
)
ALGOS = ("ppo", "sac")
# The SAC rebuild fields of config.yml `algo`, with MS-HAB's defaults.
SAC_DEFAULTS: dict[str, Any] = {
    "actor_hidden_dims": [256, 256, 256],
    "critic_hidden_dims": [256, 256, 256],
    "critic_layer_norm": True,
    "critic_dropout": None,
    "encoder_pixels_feature_dim": 50,
    "encoder_state_feature_dim": 50,
    "cnn_features": [32, 64, 128, 256],
    "cnn_filters": [3, 3, 3, 3],
    "cnn_strides": [2, 2, 2, 2],
    "cnn_padding": "valid",
    "actor_log_std_min": -20.0,
    "actor_log_std_max": 2.0,
}

PixelsIn = Mapping[str, torch.Tensor | np.ndarray]


class MSHABCheckpointError(ValueError):
    """A checkpoint folder cannot be loaded; the message names the file and what is wrong."""


class MSHABCheckpointNotFoundError(MSHABCheckpointError, FileNotFoundError):
    """policy.pt or config.yml is missing."""


def _frames_as_channels(x: torch.Tensor) -> torch.Tensor:
    """(B, F, 1, H, W) -> (B, F, H, W): the stacked frames become the conv input channels."""
    if x.ndim == 5:
        return x.reshape(x.shape[0], x.shape[1] * x.shape[2], x.shape[3], x.shape[4])
    if x.ndim == 4:
        return x
    raise ValueError(f"depth stack is {tuple(x.shape)}; expected (B, F, 1, H, W) or (B, F, H, W)")


# ----------------------------------------------------------------------------------- PPO
class NatureCNN(nn.Module):
    """PPO feature net: per camera Conv(8/4) Conv(4/2) Conv(3/1) + Linear(-> 256), state Linear.

    `extractors[<cam>_depth]` = Sequential(Sequential(conv, ReLU, conv, ReLU, conv, ReLU,
    Flatten), Sequential(Linear, ReLU)); `extractors["state"]` = Linear(state_dim, 256). Output:
    concatenation in the order [cameras..., state] (768 for two cameras)."""

    def __init__(
        self,
        pixel_keys: Sequence[str],
        *,
        in_frames: int = MSHAB_FRAME_STACK,
        state_dim: int = MSHAB_STATE_DIM,
        image_size: tuple[int, int] = MSHAB_IMAGE_SIZE,
        feature_dim: int = 256,
        state_feature_dim: int = 256,
    ) -> None:
        super().__init__()
        self.pixel_keys = tuple(pixel_keys)
        extractors: dict[str, nn.Module] = {}
        for key in self.pixel_keys:
            cnn = nn.Sequential(
                nn.Conv2d(in_frames, 32, kernel_size=8, stride=4, padding=0),
                nn.ReLU(),
                nn.Conv2d(32, 64, kernel_size=4, stride=2, padding=0),
                nn.ReLU(),
                nn.Conv2d(64, 64, kernel_size=3, stride=1, padding=0),
                nn.ReLU(),
                nn.Flatten(),
            )
            with torch.no_grad():
                n_flat = cnn(torch.zeros(1, in_frames, *image_size)).shape[1]
            extractors[key] = nn.Sequential(
                cnn, nn.Sequential(nn.Linear(n_flat, feature_dim), nn.ReLU())
            )
        extractors["state"] = nn.Linear(state_dim, state_feature_dim)
        self.extractors = nn.ModuleDict(extractors)
        self.out_features = feature_dim * len(self.pixel_keys) + state_feature_dim

    def forward(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """pixels: depth mm (B, F, 1, H, W) per key; state (B, state_dim) -> (B, out_features)."""
        feats = []
        for key in self.pixel_keys:
            depth_mm = _frames_as_channels(pixels[key]).float()
            feats.append(self.extractors[key](1.0 - torch.tanh(depth_mm / 1000.0)))
        feats.append(self.extractors["state"](state))
        return torch.cat(feats, dim=1)


class PPOAgent(nn.Module):
    """MS-HAB's PPO agent: `feature_net` (NatureCNN), `critic` and `actor_mean`
    (Linear(768, 512) ReLU Linear), `actor_logstd` (1, action_dim)."""

    def __init__(
        self,
        pixel_keys: Sequence[str] = tuple(pixel_key(c) for c in MSHAB_CAMERAS),
        *,
        in_frames: int = MSHAB_FRAME_STACK,
        state_dim: int = MSHAB_STATE_DIM,
        action_dim: int = MSHAB_ACTION_DIM,
        image_size: tuple[int, int] = MSHAB_IMAGE_SIZE,
        hidden_dim: int = 512,
    ) -> None:
        super().__init__()
        self.actor_logstd = nn.Parameter(torch.full((1, action_dim), -0.5))
        self.feature_net = NatureCNN(
            pixel_keys, in_frames=in_frames, state_dim=state_dim, image_size=image_size
        )
        n = self.feature_net.out_features
        self.critic = nn.Sequential(nn.Linear(n, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1))
        self.actor_mean = nn.Sequential(
            nn.Linear(n, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, action_dim)
        )

    def get_value(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """(B, 1) value estimate."""
        return self.critic(self.feature_net(pixels, state))

    def act(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """Deterministic action: the raw actor mean (B, action_dim), no tanh, no clip."""
        return self.actor_mean(self.feature_net(pixels, state))

    def forward(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        return self.act(pixels, state)


# ----------------------------------------------------------------------------------- SAC
def _conv_padding(padding: Any, kernel: int) -> int | str:
    """`cnn_padding` as MS-HAB's SharedCNN hands it to nn.Conv2d (mshab/agents/sac/modules.py,
    07602db): torch's own 'valid' / 'same' (torch refuses 'same' with stride > 1) or an int."""
    if padding in ("valid", "same"):
        return str(padding)
    if isinstance(padding, int) and not isinstance(padding, bool):
        return padding
    raise MSHABCheckpointError(f"cnn_padding {padding!r}: expected 'valid', 'same' or an int")


class SACConvNet(nn.Module):
    """SAC per-camera CNN: `layers` = Conv ReLU Conv ReLU ... Conv (no ReLU after the last)."""

    def __init__(
        self,
        in_channels: int,
        features: Sequence[int],
        filters: Sequence[int],
        strides: Sequence[int],
        padding: Any,
    ) -> None:
        super().__init__()
        if not (len(features) == len(filters) == len(strides)) or not features:
            raise MSHABCheckpointError(
                f"cnn_features {list(features)}, cnn_filters {list(filters)} and cnn_strides "
                f"{list(strides)} must be non-empty and of one length"
            )
        layers: list[nn.Module] = []
        c_in = in_channels
        for i, (c_out, k, s) in enumerate(zip(features, filters, strides, strict=True)):
            if i:
                layers.append(nn.ReLU())
            layers.append(
                nn.Conv2d(
                    c_in, int(c_out), int(k), stride=int(s), padding=_conv_padding(padding, k)
                )
            )
            c_in = int(c_out)
        self.layers = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) raw depth mm -> (B, flat)."""
        return self.layers(x).flatten(1)


class Projection(nn.Module):
    """`projection` = Linear -> LayerNorm -> Tanh."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.projection = nn.Sequential(
            nn.Linear(in_dim, out_dim), nn.LayerNorm(out_dim), nn.Tanh()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.projection(x)


class SACEncoder(nn.Module):
    """`cnns[<cam>]`, `pixels_projections[<cam>]` (cameras sorted by name) and
    `state_projection`. Output [proj(cnn(cam)) for cams sorted..., proj(state)]."""

    def __init__(
        self,
        pixel_keys: Sequence[str],
        *,
        in_frames: int,
        state_dim: int,
        image_size: tuple[int, int],
        cnn_features: Sequence[int],
        cnn_filters: Sequence[int],
        cnn_strides: Sequence[int],
        cnn_padding: Any,
        pixels_feature_dim: int,
        state_feature_dim: int,
    ) -> None:
        super().__init__()
        self.pixel_keys = tuple(sorted(pixel_keys))
        self.cnns = nn.ModuleDict(
            {
                k: SACConvNet(in_frames, cnn_features, cnn_filters, cnn_strides, cnn_padding)
                for k in self.pixel_keys
            }
        )
        projections = {}
        for k in self.pixel_keys:
            with torch.no_grad():
                n_flat = self.cnns[k](torch.zeros(1, in_frames, *image_size)).shape[1]
            projections[k] = Projection(n_flat, pixels_feature_dim)
        self.pixels_projections = nn.ModuleDict(projections)
        self.state_projection = Projection(state_dim, state_feature_dim)
        self.out_features = pixels_feature_dim * len(self.pixel_keys) + state_feature_dim

    def forward(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """pixels: raw depth mm (B, F, 1, H, W) per key; state (B, state_dim)."""
        feats = [
            self.pixels_projections[k](self.cnns[k](_frames_as_channels(pixels[k]).float()))
            for k in self.pixel_keys
        ]
        feats.append(self.state_projection(state))
        return torch.cat(feats, dim=1)


def _mlp(
    in_dim: int,
    hidden: Sequence[int],
    out_dim: int,
    *,
    layer_norm: bool = False,
    dropout: float | None = None,
) -> nn.Sequential:
    """Linear [Dropout] [LayerNorm] ReLU per hidden layer, then Linear(out_dim)."""
    layers: list[nn.Module] = []
    d = in_dim
    for h in hidden:
        layers.append(nn.Linear(d, int(h)))
        if dropout:
            # MS-HAB's critic MLP order (mshab/agents/sac/modules.py, 07602db): Linear, Dropout,
            # LayerNorm, ReLU.
            layers.append(nn.Dropout(float(dropout)))
        if layer_norm:
            layers.append(nn.LayerNorm(int(h)))
        layers.append(nn.ReLU())
        d = int(h)
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class SACActor(nn.Module):
    """`encoder` + `mlp` -> (mu, raw log std); action tanh(mu), log std squashed into
    [log_std_min, log_std_max]."""

    def __init__(
        self,
        encoder: SACEncoder,
        hidden_dims: Sequence[int],
        action_dim: int,
        log_std_min: float,
        log_std_max: float,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        self.mlp = _mlp(encoder.out_features, hidden_dims, 2 * action_dim)
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)

    def forward(
        self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(tanh(mu) (B, A), log_std (B, A))."""
        mu, log_std = self.mlp(self.encoder(pixels, state)).chunk(2, dim=-1)
        log_std = torch.tanh(log_std)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1)
        return torch.tanh(mu), log_std


class QFunction(nn.Module):
    """`mlp` on [encoded obs, action] -> (B, 1)."""

    def __init__(
        self,
        in_dim: int,
        hidden_dims: Sequence[int],
        *,
        layer_norm: bool,
        dropout: float | None,
    ) -> None:
        super().__init__()
        self.mlp = _mlp(in_dim, hidden_dims, 1, layer_norm=layer_norm, dropout=dropout)

    def forward(self, obs_features: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([obs_features, action], dim=1))


class SACCritic(nn.Module):
    """`encoder` + twin `Q1`, `Q2`."""

    def __init__(
        self,
        encoder: SACEncoder,
        hidden_dims: Sequence[int],
        action_dim: int,
        *,
        layer_norm: bool,
        dropout: float | None,
    ) -> None:
        super().__init__()
        self.encoder = encoder
        n = encoder.out_features + action_dim
        self.Q1 = QFunction(n, hidden_dims, layer_norm=layer_norm, dropout=dropout)
        self.Q2 = QFunction(n, hidden_dims, layer_norm=layer_norm, dropout=dropout)

    def forward(
        self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor, action: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(q1 (B, 1), q2 (B, 1))."""
        obs = self.encoder(pixels, state)
        return self.Q1(obs, action), self.Q2(obs, action)


class SACAgent(nn.Module):
    """MS-HAB's SAC agent: `actor`, `critic`, `critic_target`. The actor's encoder shares its
    CNNs with the critic's (the state dict lists them under both prefixes); projections are
    separate; `critic_target` is a full copy."""

    def __init__(
        self,
        pixel_keys: Sequence[str] = tuple(pixel_key(c) for c in MSHAB_CAMERAS),
        *,
        in_frames: int = MSHAB_FRAME_STACK,
        state_dim: int = MSHAB_STATE_DIM,
        action_dim: int = MSHAB_ACTION_DIM,
        image_size: tuple[int, int] = MSHAB_IMAGE_SIZE,
        **algo: Any,
    ) -> None:
        super().__init__()
        unknown = sorted(set(algo) - set(SAC_DEFAULTS))
        if unknown:
            raise TypeError(f"unknown SAC fields {unknown}; known: {sorted(SAC_DEFAULTS)}")
        cfg = {**SAC_DEFAULTS, **{k: v for k, v in algo.items() if v is not None}}
        cfg["critic_dropout"] = algo.get("critic_dropout")
        self.algo_cfg = cfg

        def encoder() -> SACEncoder:
            return SACEncoder(
                pixel_keys,
                in_frames=in_frames,
                state_dim=state_dim,
                image_size=image_size,
                cnn_features=cfg["cnn_features"],
                cnn_filters=cfg["cnn_filters"],
                cnn_strides=cfg["cnn_strides"],
                cnn_padding=cfg["cnn_padding"],
                pixels_feature_dim=int(cfg["encoder_pixels_feature_dim"]),
                state_feature_dim=int(cfg["encoder_state_feature_dim"]),
            )

        def critic() -> SACCritic:
            return SACCritic(
                encoder(),
                cfg["critic_hidden_dims"],
                action_dim,
                layer_norm=bool(cfg["critic_layer_norm"]),
                dropout=cfg["critic_dropout"],
            )

        self.critic = critic()
        self.critic_target = critic()
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor = SACActor(
            encoder(),
            cfg["actor_hidden_dims"],
            action_dim,
            float(cfg["actor_log_std_min"]),
            float(cfg["actor_log_std_max"]),
        )
        # Shared conv tensors (SAC-AE style): the actor's encoder uses the critic's CNNs.
        self.actor.encoder.cnns = self.critic.encoder.cnns

    def act(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        """Deterministic action tanh(mu) (B, action_dim) in [-1, 1]."""
        return self.actor(pixels, state)[0]

    def forward(self, pixels: Mapping[str, torch.Tensor], state: torch.Tensor) -> torch.Tensor:
        return self.act(pixels, state)


# ---------------------------------------------------------------------------- building
def count_parameters(module: nn.Module) -> int:
    """Unique parameters (shared tensors counted once)."""
    return sum(p.numel() for p in module.parameters())


def _algo_section(config: Mapping[str, Any], where: str) -> dict[str, Any]:
    algo = config.get("algo") if isinstance(config, Mapping) else None
    if not isinstance(algo, Mapping):
        raise MSHABCheckpointError(f"{where}: no `algo` section (an MS-HAB training config.yml)")
    name = algo.get("name")
    if name not in ALGOS:
        raise MSHABCheckpointError(
            f"{where}: unknown algo.name {name!r}; MS-HAB RL checkpoints are {' or '.join(ALGOS)}"
        )
    return dict(algo)


def _frame_stack(config: Mapping[str, Any]) -> int:
    env = config.get("eval_env") or config.get("env") or {}
    fs = env.get("frame_stack") if isinstance(env, Mapping) else None
    return int(fs) if fs else MSHAB_FRAME_STACK


def build_mshab_agent(config: Mapping[str, Any], *, where: str = "config") -> nn.Module:
    """The untrained agent a config.yml describes (`algo.name` ppo | sac; for SAC the rebuild
    fields of `SAC_DEFAULTS` under `algo`; frame stack from `env.frame_stack`)."""
    algo = _algo_section(config, where)
    frames = _frame_stack(config)
    if algo["name"] == "ppo":
        return PPOAgent(in_frames=frames)
    fields = {k: algo[k] for k in SAC_DEFAULTS if k in algo}
    try:
        return SACAgent(in_frames=frames, **fields)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise MSHABCheckpointError(f"{where}: cannot build the SAC agent: {exc}") from exc


def file_sha256(path: str | Path, chunk_bytes: int = 1 << 20) -> str:
    """Full hex sha256 of a file."""
    sha = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk_bytes), b""):
            sha.update(block)
    return sha.hexdigest()


def _resolve(path: str | Path) -> tuple[Path, Path]:
    path = Path(path).expanduser()
    if path.is_dir():
        policy, config = path / "policy.pt", path / "config.yml"
    elif path.suffix == ".pt" or path.is_file():
        policy, config = path, path.parent / "config.yml"
    else:
        raise MSHABCheckpointNotFoundError(
            f"{path}: no such checkpoint folder or policy.pt; {_HUB_HINT}"
        )
    for f, what in ((policy, "checkpoint"), (config, "training config beside the checkpoint")):
        if not f.is_file():
            raise MSHABCheckpointNotFoundError(f"{f}: missing ({what}); {_HUB_HINT}")
    return policy.resolve(), config.resolve()


def _load_state_dict(policy: Path) -> dict[str, torch.Tensor]:
    try:
        ckpt = torch.load(policy, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, ...
        raise MSHABCheckpointError(
            f"{policy}: cannot load with torch.load(weights_only=True): {type(exc).__name__}: "
            f"{str(exc).splitlines()[0] if str(exc) else ''}"
        ) from exc
    if isinstance(ckpt, Mapping) and isinstance(ckpt.get("agent"), Mapping):
        state = ckpt["agent"]
    elif (
        isinstance(ckpt, Mapping)
        and ckpt
        and all(isinstance(v, torch.Tensor) for v in ckpt.values())
    ):
        state = ckpt  # a bare state dict
    else:
        keys = sorted(ckpt) if isinstance(ckpt, Mapping) else type(ckpt).__name__
        raise MSHABCheckpointError(
            f"{policy}: expected a dict with the agent's state dict under 'agent' (what MS-HAB's "
            f"train_ppo.py / train_sac.py save), found {keys}"
        )
    return dict(state)


def _guess_algo(state: Mapping[str, torch.Tensor]) -> str | None:
    """Which MS-HAB agent a state dict's names belong to (None: neither)."""
    if "actor_logstd" in state or any(k.startswith("feature_net.") for k in state):
        return "ppo"
    if any(k.startswith(("actor.encoder.", "critic_target.")) for k in state):
        return "sac"
    return None


def _strict_load(
    agent: nn.Module, state: Mapping[str, torch.Tensor], policy: Path, algo: str
) -> None:
    own = agent.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs network {tuple(own[k].shape)}"
        for k in own
        if k in state and tuple(state[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or shapes:

        def listing(items: list[str]) -> str:
            return ", ".join(items[:12]) + (
                f", ... ({len(items)} in all)" if len(items) > 12 else ""
            )

        parts = []
        if missing:
            parts.append(f"missing keys: {listing(missing)}")
        if unexpected:
            parts.append(f"unexpected keys: {listing(unexpected)}")
        if shapes:
            parts.append(f"shape mismatches: {listing(shapes)}")
        looks = _guess_algo(state)
        if looks and looks != algo:
            parts.append(
                f"the checkpoint's keys look like MS-HAB's {looks.upper()} agent: check algo.name "
                "in config.yml"
            )
        raise MSHABCheckpointError(
            f"{policy}: state dict does not match MS-HAB's {algo.upper()} agent built from "
            f"config.yml (algo.name {algo!r}); " + "; ".join(parts)
        )
    agent.load_state_dict(state, strict=True)


@contextlib.contextmanager
def _no_tf32(device: torch.device) -> Iterator[None]:
    """TF32 off for convolutions and matmuls on CUDA (it moves actions by ~1e-3)."""
    if device.type != "cuda":
        yield
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        saved = (torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32)
        torch.backends.cudnn.allow_tf32 = False
        torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.backends.cudnn.allow_tf32, torch.backends.cuda.matmul.allow_tf32 = saved


# ------------------------------------------------------------------------------ expert
class MSHABExpert:
    """An MS-HAB PPO / SAC checkpoint as an `Expert` on raw env observations.

    Keeps a 3-frame depth stack per camera and env; `reset(env, obs, env_ids)` refills those
    envs with their first frame. `act` returns deterministic (B, 13) float32 actions: PPO's
    raw actor mean (may leave [-1, 1]; the collector clips), SAC's tanh(mu).
    """

    def __init__(
        self,
        agent: nn.Module,
        algo: str,
        *,
        config: Mapping[str, Any] | None = None,
        checkpoint_path: str | Path | None = None,
        checkpoint_sha256: str | None = None,
        device: torch.device | str = "cpu",
        cameras: Sequence[str] = MSHAB_CAMERAS,
    ) -> None:
        if algo not in ALGOS:
            raise ValueError(f"algo {algo!r}: expected one of {ALGOS}")
        self.device = torch.device(device)
        self.agent = agent.to(self.device).eval()
        self.algo = algo
        self.config: dict[str, Any] = dict(config or {})
        self.checkpoint_path = str(checkpoint_path) if checkpoint_path else None
        self.checkpoint_sha256 = checkpoint_sha256
        self.cameras = tuple(cameras)
        self.pixel_keys = tuple(pixel_key(c) for c in self.cameras)
        self.num_frames = _frame_stack(self.config)
        self.frames = FrameStack(self.num_frames)
        self.name = f"mshab_{algo}"

    @property
    def num_parameters(self) -> int:
        """Unique parameters of the whole agent."""
        return count_parameters(self.agent)

    # ---- the network on MS-HAB's input format
    def forward(self, pixels: PixelsIn, state: torch.Tensor | np.ndarray) -> torch.Tensor:
        """Deterministic action (B, 13) float32 on the expert's device, from MS-HAB's policy
        inputs: `pixels[<cam>_depth]` depth mm (B, F, 1, H, W) (or (B, F, H, W)), `state`
        (B, 42). No grad."""
        missing = [k for k in self.pixel_keys if k not in pixels]
        if missing:
            raise KeyError(f"pixels lacks {missing} (has {sorted(pixels)})")
        px = {
            k: torch.as_tensor(pixels[k], device=self.device, dtype=torch.float32)
            for k in self.pixel_keys
        }
        st = torch.as_tensor(state, device=self.device, dtype=torch.float32)
        with torch.no_grad(), _no_tf32(self.device):
            return self.agent.act(px, st)

    # ---- the Expert protocol
    def reset(self, env: Any, obs: dict[str, Any], env_ids: np.ndarray | None) -> None:
        """Refill the frame stacks of `env_ids` (None: all) with their first depth frame from
        `obs` (the raw observation of all envs, or of only those envs)."""
        self.frames.reset(depth_frames(obs, self.cameras, device=self.device), env_ids)

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        """(num_envs, 13) float32 actions for the raw observation `obs`. Pushes its depth
        frames onto the stacks (envs just reset keep their filled stack)."""
        stacked = self.frames.push(depth_frames(obs, self.cameras, device=self.device))
        state = mshab_state(obs, device=self.device)
        action = self.forward(stacked, state)
        return to_numpy(action, np.float32)

    def describe(self) -> dict[str, Any]:
        """JSON-serializable: algo, checkpoint path and digest, config summary."""
        env = self.config.get("env") or {}
        algo = self.config.get("algo") or {}
        summary: dict[str, Any] = {
            "env_id": env.get("env_id"),
            "obs_mode": env.get("obs_mode"),
            "frame_stack": self.num_frames,
            "task_plan_fp": env.get("task_plan_fp"),
            "seed": self.config.get("seed"),
            "exp_name": (self.config.get("logger") or {}).get("exp_name"),
        }
        if self.algo == "sac":
            summary.update({k: _jsonable(algo.get(k, SAC_DEFAULTS[k])) for k in SAC_DEFAULTS})
        return {
            "expert": "mshab",
            "algo": self.algo,
            "checkpoint": self.checkpoint_path,
            "checkpoint_sha256": self.checkpoint_sha256[:16] if self.checkpoint_sha256 else None,
            "deterministic": True,
            "action": "actor mean, raw (no clip)" if self.algo == "ppo" else "tanh(mu)",
            "num_parameters": self.num_parameters,
            "cameras": list(self.cameras),
            "config": summary,
        }


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    if isinstance(value, str | int | float | bool) or value is None:
        return value
    return str(value)


def load_mshab_expert(path: str | Path, *, device: torch.device | str = "cpu") -> MSHABExpert:
    """Load an MS-HAB RL checkpoint: a folder with policy.pt + config.yml, or the policy.pt
    path (config.yml beside it). The network is built from config.yml and the state dict
    (`torch.load(policy.pt, weights_only=True)["agent"]`) loads strictly.

    Raises MSHABCheckpointNotFoundError (a missing file) or MSHABCheckpointError (unreadable
    file, unknown algo, state-dict mismatch listing missing / unexpected keys), naming the file.
    """
    policy, config_path = _resolve(path)
    try:
        config = yaml.safe_load(config_path.read_text())
    except yaml.YAMLError as exc:
        raise MSHABCheckpointError(f"{config_path}: cannot parse YAML: {exc}") from exc
    if not isinstance(config, Mapping):
        raise MSHABCheckpointError(f"{config_path}: not a mapping (an MS-HAB config.yml)")
    algo = _algo_section(config, str(config_path))["name"]
    agent = build_mshab_agent(config, where=str(config_path))
    state = _load_state_dict(policy)
    _strict_load(agent, state, policy, algo)
    return MSHABExpert(
        agent,
        algo,
        config=config,
        checkpoint_path=policy,
        checkpoint_sha256=file_sha256(policy),
        device=device,
    )


def expert_from_spec(spec: dict[str, Any]) -> MSHABExpert:
    """The factory `experts.make_expert` uses: `spec["checkpoint_path"]` is the resolved
    checkpoint folder or policy.pt of a task's `expert.checkpoint` pattern."""
    path = spec.get("checkpoint_path") or spec.get("checkpoint")
    if not path:
        raise MSHABCheckpointError(f"expert spec {spec} names no checkpoint_path")
    return load_mshab_expert(path, device=spec.get("device", "cpu"))
