"""Noise schedules: diffusers DDPMScheduler for training, DDIMScheduler for inference.

Paper: squared-cosine betas, 100 training steps, sample (x0) prediction with clipping to
[-1, 1] (actions are normalized to that range), DDIM with 10 deterministic steps (eta = 0).
"""

from __future__ import annotations

import torch

from geohat_data.policy.config import DiffusionConfig


class DiffusionSchedules:
    """The training noiser and the inference sampler of one DiffusionConfig."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        from diffusers import DDIMScheduler, DDPMScheduler

        self.cfg = cfg
        common = dict(
            num_train_timesteps=cfg.num_train_timesteps,
            beta_schedule=cfg.beta_schedule,
            prediction_type=cfg.prediction_type,
            clip_sample=cfg.clip_sample,
            clip_sample_range=cfg.clip_sample_range,
        )
        self.train_scheduler = DDPMScheduler(**common)
        self.sampler = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0)
        self.sampler.set_timesteps(cfg.num_inference_steps)

    @property
    def num_train_timesteps(self) -> int:
        return self.cfg.num_train_timesteps

    @property
    def inference_timesteps(self) -> list[int]:
        """Descending DDIM steps, e.g. [90, 80, ..., 0] for 10 of 100."""
        return [int(t) for t in self.sampler.timesteps]

    def sample_timesteps(
        self, batch: int, device: torch.device, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """(batch,) int64 diffusion steps, uniform over [0, num_train_timesteps)."""
        t = torch.randint(
            0,
            self.num_train_timesteps,
            (batch,),
            generator=generator,
            device=generator.device if generator is not None else device,
        )
        return t.to(device)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_k = sqrt(abar_k) x0 + sqrt(1 - abar_k) noise (paper eq. 4)."""
        return self.train_scheduler.add_noise(x0, noise, t)

    def target(self, x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """What the network regresses: x0 for prediction_type "sample", else the noise."""
        return x0 if self.cfg.prediction_type == "sample" else noise

    def step(self, model_output: torch.Tensor, t: int, x: torch.Tensor) -> torch.Tensor:
        """One deterministic DDIM update x_t -> x_{t - 100 / steps}, in float32."""
        out = self.sampler.step(model_output.float(), t, x.float(), eta=0.0)
        return out.prev_sample
