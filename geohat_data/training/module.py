"""The LightningModule of GeoHAT training: loss, AdamW with warmup + cosine, EMA, validation
with the EMA weights, and the checkpoint payload that makes a checkpoint self-contained.

Every checkpoint Lightning writes carries, under `CHECKPOINT_KEY`, the model config, the
training config, the normalization statistics, the embodiment, the camera names and crop, the
datasets' seeds and the EMA state (see `geohat_data.training.checkpoint`), so
`load_policy(path)` needs nothing else.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch

from geohat_data.training.checkpoint import CHECKPOINT_KEY, build_policy
from geohat_data.training.config import EMAConfig
from geohat_data.training.meta import META_FORMAT, META_VERSION, RunMeta

# Validation draws its diffusion timesteps and noise from this seed (plus the batch index), so
# validation losses of different steps compare the same draws.
VAL_SEED = 1234


def make_ema(parameters: list[torch.nn.Parameter], ema: EMAConfig) -> Any:
    """diffusers' EMAModel with the power-law warmup (decay = 1 - (1 + step / inv_gamma) ** -power,
    capped at max_value): diffusion_policy's and the paper's EMA (power 0.75).

    foreach: one multi-tensor update instead of two small ops per parameter tensor in Python
    (the same arithmetic; ~20x faster for the tiny config's 116 tensors on one CPU core)."""
    from diffusers.training_utils import EMAModel

    return EMAModel(
        parameters,
        decay=float(ema.max_value),
        min_decay=float(ema.min_value),
        update_after_step=int(ema.update_after_step),
        use_ema_warmup=True,
        inv_gamma=float(ema.inv_gamma),
        power=float(ema.power),
        foreach=True,
    )


def _fused_adamw_supported(parameters: list[torch.nn.Parameter]) -> bool | None:
    """True where torch's fused AdamW takes these parameters (floating point, CPU or CUDA);
    None (torch's default choice) otherwise."""
    ok = bool(parameters) and all(
        p.dtype.is_floating_point and p.device.type in ("cpu", "cuda") for p in parameters
    )
    return True if ok else None


class GeoHATLitModule(pl.LightningModule):
    """Trains a GeoHATPolicy on GeoHATDataset batches.

    Args:
        meta: the run description stored in every checkpoint (`meta.RunMeta`, or its dict).
        val_sample_batches: validation batches on which the EMA policy also samples actions
            (DDIM) and logs their MSE to the data (`val/action_mse`, normalized units).
        load_pretrained: load the model config's backbone weights file (a fresh run; a resumed
            one gets every weight from its checkpoint).
    """

    def __init__(
        self,
        meta: RunMeta | Mapping[str, Any],
        val_sample_batches: int = 1,
        load_pretrained: bool = False,
        lr_schedule_spans: str = "steps",
    ) -> None:
        super().__init__()
        self.run = meta if isinstance(meta, RunMeta) else RunMeta.from_dict(meta)
        self.meta = self.run.to_dict()
        # Stored as Lightning hyperparameters too (plain data), for LightningModule tooling.
        self.save_hyperparameters({"meta": self.meta, "val_sample_batches": val_sample_batches})
        self.training_cfg = self.run.training
        self.val_sample_batches = int(val_sample_batches)
        if lr_schedule_spans not in ("steps", "time"):
            raise ValueError(f"lr_schedule_spans {lr_schedule_spans!r}: 'steps' or 'time'")
        # "time": the cosine's end is re-planned by training.budget's callback as the run goes.
        self.lr_schedule_spans = lr_schedule_spans
        self.policy = build_policy(self.run, load_pretrained=load_pretrained)
        # In named_parameters order, so the EMA's shadow list maps to the same names at load time.
        trainable = {id(p) for p in self.policy.trainable_parameters()}
        named = [(n, p) for n, p in self.policy.named_parameters() if id(p) in trainable]
        self._trainable_names = [n for n, _ in named]
        self._trainable = [p for _, p in named]
        ema_cfg = self.training_cfg.ema
        self.ema = make_ema(self._trainable, ema_cfg) if ema_cfg.enabled else None
        self._ema_swapped = False
        # Training wall seconds: of the starts before this one (from the resumed checkpoint),
        # and when this start's fit began.
        self._elapsed_before_s = 0.0
        self._fit_t0: float | None = None

    def start_from(self, loaded: Any) -> None:
        """Fine-tuning: the policy takes a checkpoint's EMA weights (its raw ones without EMA)
        and the EMA restarts from them (`checkpoint.LoadedCheckpoint` of the same model)."""
        from geohat_data.training.checkpoint import policy_from_checkpoint

        source = policy_from_checkpoint(loaded, use_ema=True)
        self.policy.load_state_dict(source.state_dict())
        if self.ema is not None:
            self.ema = make_ema(self._trainable, self.training_cfg.ema)

    @property
    def trainable(self) -> list[torch.nn.Parameter]:
        """The trained parameters, in named_parameters order (what the optimizer and EMA see)."""
        return self._trainable

    # ------------------------------------------------------------------------ EMA helpers
    def _ema_to_device(self) -> None:
        if (
            self.ema is not None
            and self.ema.shadow_params
            and self.ema.shadow_params[0].device != self._trainable[0].device
        ):
            self.ema.to(device=self._trainable[0].device)

    def swap_in_ema(self) -> None:
        """Put the EMA weights into the policy (the raw ones kept aside); no-op without EMA."""
        if self.ema is None or self._ema_swapped:
            return
        self._ema_to_device()
        self.ema.store(self._trainable)
        self.ema.copy_to(self._trainable)
        self._ema_swapped = True

    def swap_out_ema(self) -> None:
        """Restore the raw training weights after `swap_in_ema`."""
        if self.ema is None or not self._ema_swapped:
            return
        self.ema.restore(self._trainable)
        self._ema_swapped = False

    # ------------------------------------------------------------------------ training
    def on_fit_start(self) -> None:
        self._fit_t0 = time.perf_counter()

    def train_elapsed_s(self) -> float:
        """Wall seconds of training so far, summed over the run's starts (validation and
        checkpoint writes included; a start's set-up before `fit` not)."""
        now = 0.0 if self._fit_t0 is None else time.perf_counter() - self._fit_t0
        return self._elapsed_before_s + now

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        out = self.policy.compute_loss(batch)
        bs = int(batch["state"].shape[0])
        self.log("train/loss", out["loss"], prog_bar=True, batch_size=bs)
        self.log("train/loss_arm", out["loss_arm"], batch_size=bs)
        self.log("train/loss_base", out["loss_base"], batch_size=bs)
        if "loss_aux" in out:
            self.log("train/loss_aux", out["loss_aux"], batch_size=bs)
        return out["loss"]

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        # The EMA follows each optimizer step right away, inside the training step: updated in
        # on_train_batch_end it ran after the callbacks' hooks, so a checkpoint written at step
        # k (ModelCheckpoint, every_n_train_steps) held the EMA of step k - 1.
        super().optimizer_step(*args, **kwargs)
        if self.ema is not None:
            self._ema_to_device()
            self.ema.step(self._trainable)

    def configure_optimizers(self) -> dict[str, Any]:
        from diffusers.optimization import get_scheduler

        opt_cfg = self.training_cfg.optimizer
        if opt_cfg.name != "adamw":
            raise ValueError(f"training/optimizer/name {opt_cfg.name!r}: only 'adamw' is known")
        optimizer = torch.optim.AdamW(
            self._trainable,
            lr=float(opt_cfg.lr),
            betas=tuple(opt_cfg.betas),
            eps=float(opt_cfg.eps),
            weight_decay=float(opt_cfg.weight_decay),
            # One fused kernel over all tensors instead of ~10 small ops per tensor: the same
            # update, ~10x less optimizer time on CPU (where torch's default is the per-tensor
            # loop); supported for float parameters on CPU and CUDA.
            fused=_fused_adamw_supported(self._trainable),
        )
        sched_cfg = self.training_cfg.lr_scheduler
        total = (
            self.trainer.max_steps if self.trainer.max_steps > 0 else self.training_cfg.max_steps
        )
        if self.lr_schedule_spans == "time":
            from geohat_data.training.budget import WarmupCosineToTotal

            if sched_cfg.name != "cosine":
                raise ValueError(
                    f"training/lr_scheduler/name {sched_cfg.name!r}: a schedule over a time "
                    "budget is the cosine one"
                )
            scheduler = torch.optim.lr_scheduler.LambdaLR(
                optimizer, WarmupCosineToTotal(int(sched_cfg.warmup_steps), int(total))
            )
        else:
            scheduler = get_scheduler(
                sched_cfg.name,
                optimizer,
                num_warmup_steps=int(sched_cfg.warmup_steps),
                num_training_steps=int(total),
            )
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": "step"},
        }

    # ------------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        self.swap_in_ema()

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        bs = int(batch["state"].shape[0])
        gen = torch.Generator(device=self.device).manual_seed(VAL_SEED + batch_idx)
        out = self.policy.compute_loss(batch, generator=gen)
        self.log("val/loss", out["loss"], prog_bar=True, batch_size=bs, sync_dist=True)
        self.log("val/loss_arm", out["loss_arm"], batch_size=bs, sync_dist=True)
        self.log("val/loss_base", out["loss_base"], batch_size=bs, sync_dist=True)
        if "loss_aux" in out:
            self.log("val/loss_aux", out["loss_aux"], batch_size=bs, sync_dist=True)
        if batch_idx < self.val_sample_batches:
            gen = torch.Generator(device=self.device).manual_seed(VAL_SEED + batch_idx)
            pred = self.policy.predict_action(batch, generator=gen)
            err = torch.cat(
                [
                    (pred["action_arm"].float() - batch["action_arm"]).pow(2).flatten(1),
                    (pred["action_base"].float() - batch["action_base"]).pow(2).flatten(1),
                ],
                dim=1,
            ).mean()
            self.log("val/action_mse", err, batch_size=bs, sync_dist=True)

    def on_validation_epoch_end(self) -> None:
        self.swap_out_ema()

    # ------------------------------------------------------------------------ checkpoints
    def checkpoint_payload(self) -> dict[str, Any]:
        """What `CHECKPOINT_KEY` holds: the run description, the step and the EMA state."""
        payload = copy.deepcopy(self.meta)
        payload.update(
            {
                "format": META_FORMAT,
                "version": META_VERSION,
                "global_step": int(self.global_step),
                "train_elapsed_s": self.train_elapsed_s(),
                "ema": None,
            }
        )
        if self.ema is not None:
            state = self.ema.state_dict()
            state["shadow_params"] = [t.detach().cpu().clone() for t in state["shadow_params"]]
            payload["ema"] = {"names": list(self._trainable_names), "state": state}
        return payload

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self._ema_swapped:
            # Saved mid-validation: the policy holds the EMA weights, the raw ones are aside.
            raw = dict(zip(self._trainable_names, self.ema.temp_stored_params, strict=True))
            for name, tensor in raw.items():
                checkpoint["state_dict"][f"policy.{name}"] = tensor.detach().clone()
        checkpoint[CHECKPOINT_KEY] = self.checkpoint_payload()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        payload = checkpoint.get(CHECKPOINT_KEY)
        if payload is None:
            raise ValueError("not a GeoHAT training checkpoint (no 'geohat' entry)")
        self._elapsed_before_s = float(payload.get("train_elapsed_s") or 0.0)
        ema = payload.get("ema")
        if self.ema is not None and ema is not None:
            if list(ema["names"]) != self._trainable_names:
                raise ValueError(
                    "checkpoint EMA parameters do not match this model's trainable parameters"
                )
            state = dict(ema["state"])
            device = self._trainable[0].device
            state["shadow_params"] = [t.to(device) for t in state["shadow_params"]]
            self.ema.load_state_dict(state)
