"""`train`: one GeoHAT training run over one or more datasets, resumable from its own folder.

Layout of a run folder::

    <out_dir>/run.json                  config, datasets and dimensions of the run (first start)
    <out_dir>/checkpoints/last.ckpt     the latest state (weights, optimizer, EMA, normalizers...)
    <out_dir>/checkpoints/best.ckpt     lowest validation loss (EMA weights), when validating
    <out_dir>/logs/version_<n>/metrics.csv   losses, learning rate (one version per start)
    <out_dir>/train_summary.json        what the last start did

Rerunning on the same folder resumes from last.ckpt (Lightning restores the step, optimizer,
scheduler and EMA); a different model, cameras, horizon or dataset list is refused with the
differing keys named.
"""

from __future__ import annotations

import copy
import json
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from geohat_data.config import ConfigError
from geohat_data.training.budget import make_time_budget
from geohat_data.training.config import TrainingConfig, load_train_config
from geohat_data.training.meta import RunMeta

LAST_CHECKPOINT = "last.ckpt"
# A run over a time budget with no max_steps ends at the budget; this only bounds the plan.
TIME_BUDGET_STEP_CAP = 1_000_000_000
# Run-defining keys of the checkpoint payload: a rerun on the same folder must agree on these.
_RUN_KEYS = (
    "model_config",
    "state_dim",
    "arm_dim",
    "base_dim",
    "camera_names",
    "horizon",
    "n_action_steps",
    "crop_size",
)


@dataclass
class TrainResult:
    """What one call of `train` did."""

    out_dir: str
    checkpoint: str
    global_step: int
    start_step: int
    steps_this_run: int
    train_loss: float | None
    val_loss: float | None
    val_action_mse: float | None
    wall_s: float
    samples_per_s: float | None
    precision: str
    devices: int
    loss_history: list[tuple[int, float]] = field(default_factory=list)
    parameter_counts: dict[str, Any] = field(default_factory=dict)
    # The auxiliary head's MSE to its targets (normalized, EMA weights); None without a head.
    val_aux_mse: float | None = None

    def summary(self) -> str:
        def fmt(x: float | None) -> str:
            return "-" if x is None else f"{x:.4g}"

        resumed = f" (resumed at step {self.start_step})" if self.start_step else ""
        sps = "-" if self.samples_per_s is None else f"{self.samples_per_s:.1f}"
        return (
            f"{self.out_dir}: step {self.global_step}{resumed}; train loss {fmt(self.train_loss)}, "
            f"val loss {fmt(self.val_loss)} (EMA), val action MSE {fmt(self.val_action_mse)}"
            + ("" if self.val_aux_mse is None else f", val aux MSE {fmt(self.val_aux_mse)}")
            + "; "
            f"{self.steps_this_run} steps in {self.wall_s:.0f} s, {sps} samples/s "
            f"({self.precision}, {self.devices} device(s)); checkpoint {self.checkpoint}"
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _uses_gpu(accelerator: str) -> bool:
    """Whether a Lightning accelerator name runs on CUDA here."""
    return accelerator in ("gpu", "cuda") or (accelerator == "auto" and torch.cuda.is_available())


def resolve_precision(precision: str | None, accelerator: str) -> str:
    """Lightning precision: 'auto' -> bf16-mixed on a bf16-capable GPU, 32-true otherwise."""
    gpu = _uses_gpu(accelerator)
    if precision in (None, "auto"):
        return "bf16-mixed" if gpu and torch.cuda.is_bf16_supported() else "32-true"
    if precision == "32":
        return "32-true"
    if not gpu and precision in ("bf16-mixed", "16-mixed"):
        # Mixed precision on CPU is slower than fp32 for these shapes and only half-supported.
        return "32-true"
    return str(precision)


def _expected_world_size(devices: Any, accelerator: str) -> int:
    gpu = _uses_gpu(accelerator)
    if isinstance(devices, int):
        return max(1, devices if devices > 0 else (torch.cuda.device_count() if gpu else 1))
    if isinstance(devices, (list, tuple)):
        return max(1, len(devices))
    if str(devices) in ("auto", "-1"):
        return max(1, torch.cuda.device_count()) if gpu else 1
    return max(1, len(str(devices).split(","))) if "," in str(devices) else max(1, int(devices))


def _load_config(
    config: str | Path | Mapping[str, Any], overrides: Mapping[str, Any] | None
) -> tuple[dict[str, Any], str]:
    from geohat_data.policy import PolicyConfig

    if isinstance(config, Mapping):
        cfg = copy.deepcopy(dict(config))
        if overrides:
            raise ValueError("overrides apply to a config name or file, not to a loaded dict")
        if "model" not in cfg or "training" not in cfg:
            raise ConfigError(
                "a config dict needs 'model' and 'training' sections (as load_train_config returns)"
            )
        cfg["model"] = PolicyConfig.from_dict(cfg["model"]).to_dict()
        return cfg, "<dict>"
    return load_train_config(config, overrides), str(config)


def _differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += _differences(a.get(k), b.get(k), f"{prefix}{k}/")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [f"{prefix.rstrip('/')}: {a!r} -> {b!r}"]


def _without_weights(model_cfg: Any) -> Any:
    if not isinstance(model_cfg, Mapping):
        return model_cfg
    out = copy.deepcopy(dict(model_cfg))
    out.get("vision", {}).pop("weights", None)
    return out


def _check_resume(last: Path, meta: Mapping[str, Any]) -> int:
    """The step of `last`, after checking it belongs to the same run as `meta`."""
    from geohat_data.training.checkpoint import read_checkpoint

    loaded = read_checkpoint(last)
    diffs = []
    for key in _RUN_KEYS:
        old_value, new_value = loaded.meta.get(key), meta.get(key)
        if key == "model_config":
            # Where the backbone weights came from does not matter once they are in the run.
            old_value, new_value = _without_weights(old_value), _without_weights(new_value)
        diffs += _differences(old_value, new_value, f"{key}/")
    old = [d["path"] for d in loaded.meta.get("datasets", [])]
    new = [d["path"] for d in meta.get("datasets", [])]
    if old != new:
        diffs.append(f"datasets: {old} -> {new}")
    elif loaded.meta.get("normalizers") != meta.get("normalizers"):
        changed = _differences(loaded.meta.get("normalizers"), meta.get("normalizers"))
        diffs.append(
            "normalizers: the stores' statistics differ from when the run started (episodes "
            f"added or removed?), e.g. {changed[0] if changed else '?'}"
        )
    if diffs:
        shown = "\n  ".join(diffs[:12])
        raise ConfigError(
            f"{last}: this run folder was trained with another setup; refusing to resume with:\n"
            f"  {shown}\nuse a new --out folder (or the original config and datasets)"
        )
    return loaded.global_step


def _read_init(path: str | Path, cfg: Mapping[str, Any]) -> Any:
    """The checkpoint a fine-tuning run starts from; ConfigError unless the run's model config
    is the checkpoint's."""
    from geohat_data.policy.config import PolicyConfig
    from geohat_data.training.checkpoint import read_checkpoint

    init = read_checkpoint(path)
    diffs = _differences(
        _without_weights(init.meta.get("model_config")),
        _without_weights(PolicyConfig.from_dict(cfg["model"]).to_dict()),
        "model/",
    )
    if diffs:
        shown = "\n  ".join(diffs[:12])
        raise ConfigError(
            f"--init-from {path}: the model config differs from the checkpoint's:\n  {shown}\n"
            "fine-tune with the checkpoint's config (--config and --set as when it was trained)"
        )
    return init


def _check_init_fits(init: Any, meta: Mapping[str, Any]) -> None:
    """ConfigError when the data's dimensions, cameras or horizon differ from the checkpoint's."""
    diffs = []
    for key in _RUN_KEYS:
        if key != "model_config":
            diffs += _differences(init.meta.get(key), meta.get(key), f"{key}/")
    if diffs:
        raise ConfigError(
            f"--init-from {init.path}: this run's data or training setup differs from the "
            f"checkpoint's: {'; '.join(diffs[:6])}"
        )


class RunMonitor:
    """Callback (built lazily, Lightning is imported inside): loss history and throughput."""

    @staticmethod
    def make(batch_size: int) -> Any:
        import lightning.pytorch as pl

        class RunMonitor(pl.Callback):
            def __init__(self) -> None:
                self.history: list[tuple[int, float]] = []
                self.t_first: float | None = None
                self.t_last: float | None = None
                self.steps_timed = 0
                self.batch_size = batch_size

            def on_train_batch_end(
                self, trainer: Any, pl_module: Any, outputs: Any, batch: Any, batch_idx: int
            ) -> None:
                now = time.perf_counter()
                loss = outputs["loss"] if isinstance(outputs, Mapping) else outputs
                if loss is not None:
                    self.history.append((int(trainer.global_step), float(loss.detach())))
                # The first step (allocations, worker start-up) is left out of the timing.
                if self.t_first is None:
                    self.t_first = now
                else:
                    self.steps_timed += 1
                    self.t_last = now

            def samples_per_s(self, world_size: int) -> float | None:
                if not self.steps_timed or self.t_first is None or self.t_last is None:
                    return None
                dt = self.t_last - self.t_first
                return self.steps_timed * self.batch_size * world_size / dt if dt > 0 else None

        return RunMonitor()


def train(
    dataset_paths: str | Path | Sequence[str | Path],
    config: str | Path | Mapping[str, Any] = "geohat_paper",
    out_dir: str | Path = "runs/geohat",
    *,
    max_steps: int | None = None,
    devices: int | str | Sequence[int] = "auto",
    accelerator: str = "auto",
    strategy: str = "auto",
    num_nodes: int = 1,
    precision: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    batch_size: int | None = None,
    num_workers: int | None = None,
    backbone_weights: str | Path | None = None,
    cache: str = "auto",
    cache_dir: str | Path | None = None,
    limit_val_batches: int | float = 20,
    val_sample_batches: int = 1,
    final_validation: bool = True,
    resume: bool = True,
    progress: bool = True,
    max_time_s: float | None = None,
    lr_schedule_spans: str = "steps",
    keep_checkpoints: bool = False,
    callbacks: Sequence[Any] = (),
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train GeoHAT on `dataset_paths` with `config` (a pipelines/train name, a file, or a dict
    from `load_train_config`), writing checkpoints under `out_dir`.

    Args:
        max_steps: optimizer steps in total (default: the config's training/max_steps); the
            cosine schedule spans them. On resume, training continues up to this step.
        devices, accelerator, strategy: Lightning's (several GPUs: devices=N, strategy "auto"
            picks DDP; each rank takes every world_size-th batch of the shared order).
        num_nodes: machines training together (Lightning's; start the same command on each
            with the launcher's environment: torchrun / SLURM set the node rank and address).
        precision: Lightning precision; None uses the config's ('auto': bf16-mixed on GPU,
            fp32 on CPU).
        overrides: dotted config keys, e.g. {"model.geometry.input": "none"}.
        batch_size, num_workers: override the config's training values.
        backbone_weights: DINOv2 weights file (.pth / .safetensors) for a fresh start (default:
            the config's model/vision/weights); a resumed run has them in its checkpoint.
        cache: "ram", "mmap" or "auto" (RAM while the data takes under a quarter of it).
        limit_val_batches: validation batches per validation (int) or fraction (float).
        final_validation: validate the EMA weights once more after the last step.
        resume: continue from <out_dir>/checkpoints/last.ckpt when it exists; False refuses to
            touch a folder that already holds one.
        max_time_s: stop after this much wall time (the checkpoint is still written).
        lr_schedule_spans: "steps": the cosine ends at max_steps; "time": it ends at max_time_s,
            counted from this call (loading the data included; across resumes), the run
            measuring its speed as it goes and re-planning its last step (`training.budget`);
            max_steps, if given, is then a cap.
        keep_checkpoints: keep every checkpoint_every_steps checkpoint as
            checkpoints/stepNNNNNNN.ckpt (to evaluate success against training time); by
            default only last.ckpt (and best.ckpt) remain.
        init_from: fine-tune: start from this checkpoint's EMA weights (a fresh optimizer,
            schedule and EMA) and normalize with its statistics, so its policy and the new one
            read the same units; the model config must be the checkpoint's. The run's meta
            records it (`init_from`), and its training seeds count as seen in `evaluate`.

    Returns a TrainResult; the checkpoint alone rebuilds the policy (`load_policy`).
    """
    from geohat_data.training.datamodule import GeoHATDataModule, choose_cache
    from geohat_data.training.module import GeoHATLitModule

    t0 = time.perf_counter()
    if lr_schedule_spans == "time" and not max_time_s:
        raise ValueError(
            "lr_schedule_spans 'time' (--lr-schedule-spans time) needs a budget: max_time_s "
            "(--max-minutes)"
        )
    if lr_schedule_spans == "time" and max_steps is None:
        max_steps = TIME_BUDGET_STEP_CAP
    cfg, config_name = _load_config(config, overrides)
    changes = {
        k: int(v)
        for k, v in (
            ("max_steps", max_steps),
            ("batch_size", batch_size),
            ("num_workers", num_workers),
        )
        if v is not None
    }
    training = TrainingConfig.from_dict(cfg["training"]).replace(**changes)
    if backbone_weights is not None:
        cfg["model"]["vision"]["weights"] = str(backbone_weights)

    out = Path(out_dir)
    last = out / "checkpoints" / LAST_CHECKPOINT
    if last.exists() and not resume:
        raise FileExistsError(
            f"{out}: holds a run ({last}); rerun with resume to continue it, or choose a new folder"
        )
    paths = [dataset_paths] if isinstance(dataset_paths, (str, Path)) else list(dataset_paths)
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise FileNotFoundError(f"{p}: no such dataset")
    init = _read_init(init_from, cfg) if init_from is not None else None
    world = _expected_world_size(devices, accelerator) * max(1, int(num_nodes))
    if cache == "auto":
        cache = choose_cache(paths, training.data.cameras, world_size=world)
    dm = GeoHATDataModule.from_config(
        paths,
        training,
        cache=cache,
        cache_dir=cache_dir,
        progress=None if progress else False,
        normalizers=init.meta["normalizers"] if init is not None else None,
    )
    try:
        dm.setup("fit")
    except ValueError as exc:
        if init is None or not str(exc).startswith("normalizers:"):
            raise
        raise ConfigError(f"--init-from {init.path}: {exc}") from None
    meta = run_meta(dm, cfg, config_name, training, paths)
    if init is not None:
        _check_init_fits(init, meta.to_dict())
        meta.init_from = {
            "path": str(init.path.resolve()),
            "global_step": init.global_step,
            "train_elapsed_s": init.train_elapsed_s,
            "datasets": list(init.meta.get("datasets", [])),
        }
    start_step = _check_resume(last, meta.to_dict()) if last.exists() else 0

    pl_seed(training.seed + start_step)
    module = GeoHATLitModule(
        meta,
        val_sample_batches=val_sample_batches,
        load_pretrained=not start_step and init is None,
        lr_schedule_spans=lr_schedule_spans,
    )
    if init is not None and not start_step:
        module.start_from(init)
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "run.json").exists():
        summary = meta.to_dict()
        (out / "run.json").write_text(
            json.dumps(
                {k: summary[k] for k in summary if k not in ("normalizers", "datasets")}
                | {"datasets": [d["path"] for d in summary["datasets"]]},
                indent=2,
            )
        )
    prec = resolve_precision(
        precision if precision is not None else training.precision, accelerator
    )
    budget = (
        [make_time_budget(float(max_time_s), training.max_steps, t_origin=t0)]
        if lr_schedule_spans == "time"
        else []
    )
    trainer, monitor = _make_trainer(
        training,
        dm,
        out,
        world,
        accelerator=accelerator,
        devices=devices,
        strategy=strategy,
        num_nodes=num_nodes,
        precision=prec,
        max_time_s=max_time_s,
        limit_val_batches=limit_val_batches,
        progress=progress,
        callbacks=[*callbacks, *budget],
        keep_checkpoints=keep_checkpoints,
    )
    total_steps = training.max_steps
    if start_step >= total_steps:
        # Nothing left to do; Lightning would still rebuild the loaders and write a checkpoint.
        train_loss = None
    else:
        with warnings.catch_warnings():
            # A resumed run restarts its epoch's batch order (the step count, optimizer,
            # schedule and EMA are restored); Lightning warns about exactly that.
            warnings.filterwarnings("ignore", message=".*dataloader is not resumable.*")
            trainer.fit(module, datamodule=dm, ckpt_path=str(last) if start_step else None)
        # ModelCheckpoint writes last.ckpt every checkpoint_every_steps (and at validations):
        # a run whose max_steps (or max_time) is not such a step ended with last.ckpt holding
        # an earlier step, e.g. 3000 of 3185, without the end of the cosine schedule. The final
        # state is written here (on every rank; Lightning writes it from rank 0).
        trainer.save_checkpoint(str(last))
        train_loss = _metric(trainer, "train/loss")
    val_loss = val_mse = val_aux = None
    if final_validation and dm.has_val and start_step < total_steps:
        metrics = trainer.validate(module, datamodule=dm, verbose=False)
        if metrics:
            val_loss = metrics[0].get("val/loss")
            val_mse = metrics[0].get("val/action_mse")
            val_aux = metrics[0].get("val/loss_aux")
    steps_done = int(trainer.global_step) if start_step < total_steps else start_step
    result = TrainResult(
        out_dir=str(out),
        checkpoint=str(last),
        global_step=max(steps_done, start_step),
        start_step=start_step,
        steps_this_run=max(0, steps_done - start_step),
        train_loss=train_loss,
        val_loss=None if val_loss is None else float(val_loss),
        val_action_mse=None if val_mse is None else float(val_mse),
        val_aux_mse=None if val_aux is None else float(val_aux),
        wall_s=time.perf_counter() - t0,
        samples_per_s=monitor.samples_per_s(int(trainer.world_size)),
        precision=prec,
        devices=int(trainer.world_size),
        loss_history=monitor.history,
        parameter_counts=_parameter_counts(module.policy),
    )
    if trainer.is_global_zero:
        summary = result.to_dict()
        summary.pop("loss_history")
        (out / "train_summary.json").write_text(json.dumps(summary, indent=2, default=str))
        try:
            write_curves(out)
        except Exception as exc:  # a plot, never a reason to fail a finished run
            warnings.warn(f"{out}: no curves.png ({exc})", stacklevel=2)
    return result


def read_metrics(out_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """Every logged metric of a run folder (all starts: logs/version_*/metrics.csv), as
    (step, value) pairs sorted by step; a resumed start overrides the steps it repeats."""
    import csv

    series: dict[str, dict[int, float]] = {}
    versions = sorted(
        Path(out_dir, "logs").glob("version_*/metrics.csv"),
        key=lambda p: int(p.parent.name.split("_")[-1]),
    )
    for path in versions:
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                step = int(float(row.get("step") or 0))
                for key, value in row.items():
                    if key in ("step", "epoch") or value in (None, ""):
                        continue
                    series.setdefault(key, {})[step] = float(value)
    return {k: sorted(v.items()) for k, v in series.items()}


def write_curves(out_dir: str | Path) -> Path:
    """<out_dir>/curves.png: train and validation losses, validation action MSE (and the
    auxiliary head's, when the run has one) and the learning rate against the step, from the
    run's metrics.csv files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = read_metrics(out_dir)
    panels = [
        ("loss", ["train/loss", "val/loss"], True),
        ("val MSE (normalized)", ["val/action_mse", "val/loss_aux"], True),
        ("learning rate", [k for k in metrics if k.startswith("lr")], False),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 3.6))
    for ax, (title, keys, log) in zip(axes, panels, strict=True):
        for key in keys:
            if key in metrics:
                steps, values = zip(*metrics[key], strict=True)
                ax.plot(steps, values, label=key, marker="." if len(steps) < 30 else None)
        ax.set_title(title)
        ax.set_xlabel("step")
        if log and ax.has_data():
            ax.set_yscale("log")
        if ax.has_data():
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(out_dir) / "curves.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def pl_seed(seed: int) -> None:
    """Seed Python, numpy and torch (and dataloader workers) as Lightning does."""
    import lightning.pytorch as pl

    pl.seed_everything(int(seed), workers=True, verbose=False)


def run_meta(
    dm: Any, cfg: Mapping[str, Any], config_name: str, training: TrainingConfig, paths: list[Path]
) -> RunMeta:
    """The run's RunMeta from its configs and the loaded data module."""
    from geohat_data.policy.config import PolicyConfig

    train_set = dm.train_set
    assert train_set is not None
    return RunMeta(
        config_name=config_name,
        description=cfg.get("description", ""),
        model=PolicyConfig.from_dict(cfg["model"]),
        training=training,
        state_dim=dm.state_dim,
        arm_dim=dm.arm_dim,
        base_dim=dm.base_dim,
        camera_names=dm.camera_names,
        rgb_dtype=train_set.rgb_dtype,
        image_size=list(train_set.image_size),
        pointmap={
            "scale": train_set.pointmap_scale,
            "max_depth_m": train_set.max_depth_m,
            "quant_scale": _pointmap_quant_scale(paths),
        },
        normalizers=dm.normalizers_dict(),
        aux_dim=train_set.aux_dim,
        datasets=dm.dataset_summary(),
        split={
            "val_fraction": dm.val_fraction,
            "split_seed": dm.split_seed,
            "train_episodes": train_set.num_episodes,
            "val_episodes": dm.val_set.num_episodes if dm.val_set is not None else 0,
            "train_samples": len(train_set),
            "val_samples": len(dm.val_set) if dm.val_set is not None else 0,
        },
    )


def _make_trainer(
    training: TrainingConfig,
    dm: Any,
    out: Path,
    world: int,
    *,
    accelerator: str,
    devices: Any,
    strategy: str,
    num_nodes: int,
    precision: str,
    max_time_s: float | None,
    limit_val_batches: int | float,
    progress: bool,
    callbacks: Sequence[Any],
    keep_checkpoints: bool = False,
) -> tuple[Any, Any]:
    """(Lightning Trainer, throughput monitor) of a run: periodic and best checkpoints, the
    learning rate and CSV logs, validation every val_every_steps."""
    import lightning.pytorch as pl
    from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger

    ckpt_dir = out / "checkpoints"
    cbs: list[Any] = [
        ModelCheckpoint(
            dirpath=ckpt_dir,
            filename="step{step:07d}",
            auto_insert_metric_name=False,
            save_last=True,
            save_top_k=-1 if keep_checkpoints else 0,
            every_n_train_steps=training.checkpoint_every_steps,
        ),
        LearningRateMonitor(logging_interval="step"),
    ]
    if dm.has_val:
        cbs.append(
            ModelCheckpoint(
                dirpath=ckpt_dir,
                filename="best",
                monitor="val/loss",
                mode="min",
                save_top_k=1,
                auto_insert_metric_name=False,
                enable_version_counter=False,
            )
        )
    monitor = RunMonitor.make(training.batch_size)
    cbs.append(monitor)
    cbs.extend(callbacks)
    # Lightning warns when an epoch has fewer batches than the logging interval (small datasets).
    batches_per_epoch = max(1, len(dm.train_set) // (training.batch_size * world))
    log_every = max(1, min(training.log_every_steps, batches_per_epoch))
    trainer = pl.Trainer(
        accelerator=accelerator,
        devices=devices,
        strategy=strategy,
        num_nodes=num_nodes,
        precision=precision,
        max_steps=training.max_steps,
        max_epochs=-1,
        max_time={"seconds": float(max_time_s)} if max_time_s else None,
        val_check_interval=training.val_every_steps if dm.has_val else None,
        check_val_every_n_epoch=None,
        limit_val_batches=limit_val_batches if dm.has_val else 0,
        num_sanity_val_steps=0,
        log_every_n_steps=log_every,
        gradient_clip_val=training.grad_clip_norm,
        callbacks=cbs,
        logger=CSVLogger(str(out), name="logs"),
        default_root_dir=str(out),
        enable_progress_bar=progress,
        enable_model_summary=progress,
        use_distributed_sampler=False,
    )
    return trainer, monitor


def _pointmap_quant_scale(paths: Sequence[Path]) -> float | None:
    """The fixed scale the stores' layout quantizes PointMaps with (None: stored exactly);
    pooled stores must agree, or live PointMaps could not match all of them."""
    from geohat_data.store.reader import open_store

    scales = set()
    for p in paths:
        layout = open_store(p).attrs["geohat_format"]["layout"]
        codec = layout["codecs"][layout["camera_arrays"]["pointmap"]["codec"]]
        fixed = codec.get("fixed_scale")
        scales.add(float(fixed["scale"]) if fixed else None)
    if len(scales) > 1:
        raise ValueError(f"the stores quantize PointMaps differently ({sorted(map(str, scales))})")
    return scales.pop()


def _metric(trainer: Any, key: str) -> float | None:
    value = trainer.callback_metrics.get(key)
    return None if value is None else float(value)


def _parameter_counts(policy: Any) -> dict[str, Any]:
    counts = getattr(policy, "parameter_counts", None)
    try:
        raw = counts() if callable(counts) else {}
    except Exception:  # a report, never a reason to fail a finished run
        raw = {}
    return json.loads(json.dumps(raw, default=int))
