"""`evaluate`: roll a trained policy out in its task's env on unseen seeds and report the success
rate as the paper does (mean +- std over runs), optionally under depth corruptions, with videos.

Protocol (paper section 4 / appendix A.3):
- Receding horizon: the policy predicts H = 16 actions and the first `n_action_steps` = 8 are
  executed before it predicts again.
- An episode succeeds when the task's success flag is set within `max_steps` steps (default:
  the task's declared `max_steps`, 200 for every declared task as in the paper). It ends at its
  first success.
- Seeds: run r, episode k uses seed `seed_offset + r * RUN_SEED_STRIDE + k`, with
  `seed_offset` = EVAL_SEED_OFFSET (10,000,000) by default. Collection uses `seed_start + k` from
  0 (plus one seed per failed attempt), so the two never meet in practice; the seeds of every
  training episode are stored in the checkpoint and an overlap is refused.
- Depth corruptions (test time): Gaussian noise with std `depth_noise_mm` on the raw depth (mm)
  and `depth_dropout`, the fraction of all depth pixels zeroed in random rectangles
  (`geometry.perturb_depth`), both before the PointMap is computed; drawn from a generator seeded
  by the episode's seed, so a rerun reproduces them.
- Success rate per run = successes / episodes; the report gives the mean and the standard
  deviation (numpy's, ddof = 0) of the per-run rates, in percent.

On CPU each env runs in its own spawned worker process (one per core, LP_NUM_THREADS=1, as the
collector); `workers=0` runs in this process over a batch of `num_envs` envs (the GPU-sim path).
"""

from __future__ import annotations

import json
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geohat_data.embodiment import Embodiment, state_composition
from geohat_data.sim.rollout import Slot, run_episodes
from geohat_data.sim.runtime import num_envs_of

EVAL_SEED_OFFSET = 10_000_000
RUN_SEED_STRIDE = 100_000
# Seed-stream tags, so depth corruption and diffusion noise draw independent streams per episode.
_DEPTH_STREAM = 0xDE
_NOISE_STREAM = 0xD1


@dataclass(frozen=True)
class EvalJob:
    run: int
    index: int
    seed: int
    video: bool = False


@dataclass
class EpisodeResult:
    run: int
    index: int
    seed: int
    success: bool
    steps: int
    success_step: int | None
    video: str | None = None
    # MS-HAB: the episode's build config, task plan, init config and spawn indices.
    mshab: dict[str, Any] | None = None
    # A policy that feeds an auxiliary head to its decoder: the summed squared error (K,) of
    # the head's raw predictions against the env's values, and how many predictions.
    aux_sq_err: list[float] | None = None
    aux_predictions: int = 0
    aux_first_sq_err: list[float] | None = None  # the first prediction's, at the start state


@dataclass
class EvalReport:
    """Outcome of `evaluate`."""

    task: str
    checkpoint: str
    episodes: int
    runs: int
    seed_offset: int
    max_steps: int
    depth_noise_mm: float
    depth_dropout: float
    per_run: list[float]
    mean: float
    std: float
    results: list[EpisodeResult] = field(default_factory=list)
    env_steps: int = 0
    wall_s: float = 0.0
    predict_ms: float | None = None
    predictions: int = 0  # policy calls that predicted a chunk (per env batch)
    policy: dict[str, Any] = field(default_factory=dict)
    videos: list[str] = field(default_factory=list)
    # MS-HAB: the task plan split evaluated on ('val' = MS-HAB's held-out episodes).
    split: str | None = None
    # The auxiliary head in the policy's own rollouts: {"all" | "success" | "failure" |
    # "first": {target name: RMSE in the target's units}}, "first" over each episode's first
    # prediction (its start state, before the policy moved) (None: no head fed to the decoder).
    aux_rmse: dict[str, dict[str, float]] | None = None

    def summary(self) -> str:
        runs = ", ".join(f"{100 * r:.1f}" for r in self.per_run)
        perturb = []
        if self.depth_noise_mm:
            perturb.append(f"depth noise {self.depth_noise_mm:g} mm")
        if self.depth_dropout:
            perturb.append(f"depth dropout {100 * self.depth_dropout:g} %")
        cond = f"; {', '.join(perturb)}" if perturb else ""
        pred = f", {self.predict_ms:.0f} ms per prediction" if self.predict_ms else ""
        where = f" on MS-HAB's {self.split} task plans" if self.split else ""
        aux = ""
        if self.aux_rmse:
            errs = ", ".join(f"{k} {v:.3g}" for k, v in self.aux_rmse["all"].items())
            aux = f"; auxiliary head RMSE in its rollouts: {errs}"
        return (
            f"{self.task}: success {100 * self.mean:.1f} ± {100 * self.std:.1f} % "
            f"({self.runs} run(s) x {self.episodes} unseen episodes{where}, max {self.max_steps} steps, "
            f"seeds from {self.seed_offset}{cond}); per run: {runs}; "
            f"{self.env_steps} env steps in {self.wall_s:.0f} s{pred}{aux}"
        )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def eval_seeds(runs: int, episodes: int, seed_offset: int = EVAL_SEED_OFFSET) -> list[list[int]]:
    """Seeds of each run's episodes (see the module docstring)."""
    if episodes > RUN_SEED_STRIDE:
        raise ValueError(f"at most {RUN_SEED_STRIDE} episodes per run")
    return [[seed_offset + r * RUN_SEED_STRIDE + k for k in range(episodes)] for r in range(runs)]


# ------------------------------------------------------------------------------- rollouts
@dataclass(frozen=True)
class _RolloutConfig:
    """What a rollout loop needs besides the env and the policy (picklable for workers)."""

    checkpoint: str
    spec: Any  # collector.RolloutSpec
    max_steps: int
    depth_noise_mm: float
    depth_dropout: float
    video_dir: str | None
    use_ema: bool = True
    n_action_steps: int | None = None  # None: the checkpoint's training/n_action_steps
    noise_scale: float = 1.0
    base_replan_steps: int | None = None  # None: the base follows each chunk like the arm


def _video_frame(
    obs: dict[str, Any], i: int, cameras: dict[str, str], scale: float, max_depth_m: float
) -> np.ndarray:
    """One video frame of env i: per camera, RGB and depth (colour-mapped), side by side."""
    from geohat_data.arrays import to_numpy
    from geohat_data.geometry import pointmap_from_depth
    from geohat_data.view import depth_colors

    tiles = []
    for uid in cameras:
        rgb = to_numpy(obs["sensor_data"][uid]["rgb"])[i]
        depth = to_numpy(obs["sensor_data"][uid]["depth"])[i]
        K = to_numpy(obs["sensor_param"][uid]["intrinsic_cv"])[i]
        pm, valid = pointmap_from_depth(depth, K, scale=scale, max_depth_m=max_depth_m)
        tiles += [rgb, depth_colors(pm[None], valid[None], scale, max_depth_m)[0]]
    return np.concatenate(tiles, axis=1).repeat(2, axis=0).repeat(2, axis=1)


def _write_video(frames: list[np.ndarray], path: Path, fps: int) -> None:
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(path, frames, fps=fps, codec="libx264", quality=8, macro_block_size=1)


class _EvalHooks:
    """The evaluator's side of the episode loop: the policy acts (receding horizon), depth
    corruptions draw from per-episode generators, videos are recorded, results go to `emit`."""

    def __init__(
        self,
        env: Any,
        policy: Any,
        cfg: _RolloutConfig,
        emit: Callable[[EpisodeResult], None],
        on_predict: Callable[[float], None] | None,
    ) -> None:
        import torch

        spec = cfg.spec
        self.env, self.policy, self.cfg, self.spec = env, policy, cfg, spec
        self.emit, self.on_predict = emit, on_predict
        self.num_envs = num_envs_of(env)
        self.converter = policy.make_converter(
            spec.cameras,
            state_terms=list(spec.state_terms),
            privileged_extras=list(spec.privileged_extras),
            depth_noise_mm=cfg.depth_noise_mm,
            depth_dropout=cfg.depth_dropout,
        )
        policy.set_converter(self.converter)
        policy.reset(num_envs=self.num_envs)
        self.control_hz = int(round(getattr(env.unwrapped, "control_freq", 20) or 20))
        self.jobs: list[EvalJob | None] = [None] * self.num_envs
        self.rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self.frames: list[list[np.ndarray]] = [[] for _ in range(self.num_envs)]
        self.aux_sq: list[np.ndarray | None] = [None] * self.num_envs
        self.aux_first: list[np.ndarray | None] = [None] * self.num_envs
        self.aux_n = [0] * self.num_envs
        # One diffusion-noise generator per process; with a single env it is re-seeded per
        # episode, so an episode's rollout does not depend on which worker ran it.
        self.generator = torch.Generator(device=policy.device)

    def _frame(self, obs: Any, i: int) -> np.ndarray:
        c = self.converter
        return _video_frame(obs, i, self.spec.cameras, c.pointmap_scale, c.max_depth_m)

    def on_start(self, obs: Any, reset_ids: list[int], started: dict[int, Slot]) -> None:
        for i, slot in started.items():
            self.jobs[i] = slot.job
            self.rngs[i] = np.random.default_rng([slot.job.seed, _DEPTH_STREAM])
            self.frames[i] = []
            self.aux_sq[i], self.aux_first[i], self.aux_n[i] = None, None, 0
        if started:
            first = next(iter(started.values())).job
            self.generator.manual_seed(int(first.seed) * 2 + _NOISE_STREAM)
        self.policy.reset(env_ids=reset_ids)

    def act(self, obs: Any, active: list[int]) -> np.ndarray:
        for i in active:
            if self.jobs[i].video:  # type: ignore[union-attr]
                self.frames[i].append(self._frame(obs, i))
        t = time.perf_counter()
        actions = self.policy.act(obs, generator=self.generator, rngs=self.rngs, active=active)
        if self.policy.last_predicted_rows and self.on_predict is not None:
            self.on_predict(time.perf_counter() - t)
        predicted_aux = getattr(self.policy, "last_aux", None)
        truth = self.policy.aux_truth(obs) if predicted_aux else None
        if truth is not None:
            for i, pred in predicted_aux.items():
                sq = (np.asarray(pred, dtype=np.float64) - truth[i]) ** 2
                if self.aux_sq[i] is None:
                    self.aux_sq[i], self.aux_first[i] = sq, sq
                else:
                    self.aux_sq[i] = self.aux_sq[i] + sq
                self.aux_n[i] += 1
        if self.spec.zero_head_actions:
            actions[:, list(self.spec.head_action_dims)] = 0.0
        return actions

    def on_step(
        self, actions: np.ndarray, obs: Any, info: Any, success: np.ndarray, active: list[int]
    ) -> None:
        pass

    def on_continue(self, obs: Any, still: list[int]) -> None:
        pass

    def on_end(self, i: int, slot: Slot, obs: Any) -> None:
        job = slot.job
        ok = slot.first_success is not None
        video = None
        if job.video and self.cfg.video_dir:
            self.frames[i].append(self._frame(obs, i))
            tag = "success" if ok else "failure"
            path = Path(self.cfg.video_dir) / (
                f"{self.spec.task}_run{job.run}_ep{job.index:03d}_seed{job.seed}_{tag}.mp4"
            )
            _write_video(self.frames[i], path, self.control_hz)
            video = str(path)
        self.frames[i] = []
        # The report counts steps to success: the first successful step, 1-based.
        first = slot.first_success + 1 if ok else None
        sq, sq0 = self.aux_sq[i], self.aux_first[i]
        self.emit(
            EpisodeResult(
                job.run, job.index, job.seed, ok, slot.steps, first, video, slot.origin,
                aux_sq_err=None if sq is None else [float(x) for x in sq],
                aux_predictions=self.aux_n[i],
                aux_first_sq_err=None if sq0 is None else [float(x) for x in sq0],
            )
        )  # fmt: skip


def run_policy_rollouts(
    env: Any,
    policy: Any,
    cfg: _RolloutConfig,
    next_job: Callable[[], EvalJob | None],
    emit: Callable[[EpisodeResult], None],
    on_predict: Callable[[float], None] | None = None,
) -> int:
    """Roll `policy` (a RunnablePolicy) out on every env of a (batched) env until `next_job`
    returns None and all running episodes are done (`rollout.run_episodes`); returns the env
    steps taken.

    Built-in tasks end an episode at its first success and reset that env alone. MS-HAB tasks
    (`spec.full_resets`) run synchronized `max_steps` episodes and reset the whole batch, as
    MS-HAB's own evaluation does (its envs restore articulation state only on full resets); an
    episode succeeds when its success flag was set at some step (MS-HAB's success_once) and
    records the first such step."""
    from geohat_data.sim.collector import make_planner

    return run_episodes(
        env,
        _EvalHooks(env, policy, cfg, emit, on_predict),
        next_job,
        lambda job: int(job.seed),
        max_steps=cfg.max_steps,
        stop_at_success=not cfg.spec.full_resets,
        full_resets=cfg.spec.full_resets,
        planner=make_planner(cfg.spec),
    )


class EvalSession:
    """What one evaluation worker keeps (a spawned process or a Ray actor): its copy of the
    policy on the CPU and one env. A job is an EvalJob; its messages are ("predict", seconds)
    per policy call and ("result", EpisodeResult)."""

    def __init__(self, cfg: _RolloutConfig) -> None:
        from geohat_data.sim.runtime import make_env
        from geohat_data.training.checkpoint import load_policy

        self.cfg = cfg
        self.policy = load_policy(cfg.checkpoint, device="cpu", use_ema=cfg.use_ema)
        configure_sampling(self.policy, cfg.n_action_steps, cfg.noise_scale, cfg.base_replan_steps)
        self.env = make_env(cfg.spec)

    def ready(self) -> None:
        return None

    def run(self, job: EvalJob) -> list[tuple[str, Any]]:
        todo, out = [job], []
        run_policy_rollouts(
            self.env,
            self.policy,
            self.cfg,
            lambda: todo.pop() if todo else None,
            lambda r: out.append(("result", r)),
            lambda dt: out.append(("predict", dt)),
        )
        return out

    def close(self) -> None:
        self.env.close()


def _run_in_process(
    cfg: _RolloutConfig,
    policy: Any,
    num_envs: int,
    todo: list[EvalJob],
    handle: Callable[[EpisodeResult], None],
    on_predict: Callable[[float], None],
) -> int:
    from geohat_data.sim.runtime import make_env

    env = make_env(cfg.spec, num_envs)
    pending = list(todo)
    try:
        return run_policy_rollouts(
            env, policy, cfg, lambda: pending.pop(0) if pending else None, handle, on_predict
        )
    finally:
        env.close()


def _run_with_workers(
    cfg: _RolloutConfig,
    workers: int,
    todo: list[EvalJob],
    handle: Callable[[EpisodeResult], None],
    on_predict: Callable[[float], None],
    ray: Any = None,
) -> None:
    from geohat_data.sim.runtime import run_worker_pool

    pending = list(todo)
    for kind, payload in run_worker_pool(
        EvalSession,
        (cfg,),
        workers,
        lambda: pending.pop(0) if pending else None,
        "evaluation",
        ray=ray,
    ):
        if kind == "result":
            handle(payload)
        elif kind == "predict":
            on_predict(payload)


# ------------------------------------------------------------------------------- evaluate
def configure_sampling(
    policy: Any,
    n_action_steps: int | None = None,
    noise_scale: float = 1.0,
    base_replan_steps: int | None = None,
) -> None:
    """Execute the first `n_action_steps` of each predicted chunk instead of the checkpoint's
    training/n_action_steps (None: keep it), sampling from `noise_scale` x the starting noise,
    and re-plan the base alone every `base_replan_steps` steps inside a chunk (None: never);
    ValueError unless 1 <= n <= the chunk's horizon, noise_scale >= 0 and
    1 <= base_replan_steps < n (a re-plan at n or later would never come before the next chunk)."""
    if n_action_steps is not None:
        if not 1 <= int(n_action_steps) <= policy.horizon:
            raise ValueError(
                f"n_action_steps {n_action_steps}: the policy predicts {policy.horizon} actions "
                f"per chunk, so execute 1..{policy.horizon} of them"
            )
        policy.n_action_steps = int(n_action_steps)
    if not noise_scale >= 0:
        raise ValueError(f"noise_scale must be >= 0, got {noise_scale}")
    policy.noise_scale = float(noise_scale)
    if base_replan_steps is not None and not 1 <= int(base_replan_steps) < policy.n_action_steps:
        raise ValueError(
            f"base_replan_steps {base_replan_steps}: the policy executes "
            f"{policy.n_action_steps} actions per chunk, so re-plan the base every "
            f"1..{policy.n_action_steps - 1} of them"
        )
    policy.base_replan_steps = None if base_replan_steps is None else int(base_replan_steps)


def task_for_policy(task: Any, policy: Any) -> Any:
    """The task as the policy observes it: a checkpoint trained with privileged extras the task
    does not record (an ablation, e.g. the object pose in the state) is evaluated on the same
    task with those extras added to its state; any other mismatch is left for
    `_check_task_fits` to report."""
    if tuple(task.state_names) == tuple(policy.state_names):
        return task
    try:
        terms, extras = state_composition(policy.state_names)
    except ValueError:
        return task
    if list(terms) != list(task.state_terms) or not set(task.privileged_extras) <= set(extras):
        return task
    return task.replace(state={"privileged_extras": list(extras)})


def _check_task_fits(task: Any, policy: Any) -> None:
    if tuple(task.state_names) != tuple(policy.state_names):
        raise ValueError(
            f"task '{task.name}' records a {len(task.state_names)}-dim state "
            f"({', '.join(task.state_names[:3])}, ...), the checkpoint was trained on "
            f"{len(policy.state_names)} dims ({', '.join(policy.state_names[:3])}, ...): "
            "evaluate it on the task it was trained for"
        )
    env_actions = Embodiment.load(task.embodiment).action_dim
    if policy.action_dim != env_actions:
        raise ValueError(
            f"the checkpoint's embodiment '{policy.embodiment.name}' has {policy.action_dim} "
            f"action dims; task '{task.name}' ({task.embodiment}) takes {env_actions}"
        )
    names = set(task.cameras.values())
    missing = [c for c in policy.camera_names if c not in names]
    if missing:
        raise ValueError(
            f"the checkpoint needs cameras {policy.camera_names}; task '{task.name}' records "
            f"{sorted(names)}"
        )


def evaluate(
    checkpoint: str | Path,
    task: str | Any,
    episodes: int = 100,
    runs: int = 3,
    seed_offset: int = EVAL_SEED_OFFSET,
    depth_noise_mm: float = 0.0,
    depth_dropout: float = 0.0,
    save_videos: int = 0,
    *,
    video_dir: str | Path | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    num_envs: int | None = None,
    device: str | None = None,
    sim_backend: str | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    split: str | None = None,
    allow_uneven_scenes: bool = False,
    allow_seen_seeds: bool = False,
    use_ema: bool = True,
    n_action_steps: int | None = None,
    noise_scale: float = 1.0,
    base_replan_steps: int | None = None,
    progress: bool = True,
    json_out: str | Path | None = None,
    ray: Any = None,
) -> EvalReport:
    """Evaluate `checkpoint` on `task` (a name from `geohat-data tasks` or a TaskSpec).

    Args:
        episodes, runs: unseen episodes per run and the number of runs (paper: 100 x 3).
        seed_offset: first evaluation seed (see the module docstring).
        depth_noise_mm, depth_dropout: test-time depth corruptions (paper: 100 / 200 / 500 mm;
            0.1 / 0.2 / 0.5).
        save_videos: write MP4s of the first N episodes of run 0 into `video_dir`
            (default: `<checkpoint folder>/eval_videos`).
        max_steps: step limit per episode (default: the task's max_steps).
        workers, num_envs: laid out as for `collect` (`runtime.plan_env_batching`): the GPU
            sim runs one batch of `num_envs` in this process; the CPU sim one env per worker
            (default: min(usable CPUs, the task's cpu num_envs, episodes)).
        device: policy device in this process (workers always use the CPU).
        sim_backend, asset_dir, checkpoint_root: as for `collect`; an MS-HAB task checks its
            requirements first (not its expert checkpoint, which evaluation never loads) and
            raises MSHABRequirementsError with what is missing.
        split: MS-HAB task plans to evaluate on (default: the task's, train); `val` holds
            MS-HAB's held-out episodes. MS-HAB episodes run all max_steps steps in full-batch
            resets, as MS-HAB evaluates; success = success at some step.
        allow_uneven_scenes: MS-HAB batch sizes that cover the scenes unevenly.
        allow_seen_seeds: evaluate even if a seed was used for a training episode.
        n_action_steps: actions executed per predicted chunk (default: the checkpoint's
            training/n_action_steps, 8 of 16); fewer re-plans more often.
        noise_scale: scale of the sampler's starting noise (1: as trained; 0: the one
            deterministic chunk an observation gives).
        base_replan_steps: also predict every k executed steps inside a chunk and replace only
            the base dims of the queued actions (None: the base follows the chunk).
        json_out: also write the report as JSON there.
        ray: a `cluster.RayOptions`: the episodes run in Ray actors (one CPU-sim env each, by
            default one per CPU of the cluster; the checkpoint path must be readable there).
    """
    from tqdm.auto import tqdm

    from geohat_data.sim.collector import rollout_spec_for_task
    from geohat_data.sim.tasks import get_task
    from geohat_data.training.checkpoint import load_policy

    t0 = time.perf_counter()
    if episodes < 1 or runs < 1:
        raise ValueError(f"episodes and runs must be >= 1 (got {episodes}, {runs})")
    if not 0.0 <= depth_dropout <= 1.0:
        raise ValueError(f"depth_dropout is a fraction in [0, 1], got {depth_dropout}")
    if depth_noise_mm < 0:
        raise ValueError(f"depth_noise_mm must be >= 0, got {depth_noise_mm}")
    spec_task = (get_task(task) if isinstance(task, str) else task).with_split(split)
    backend = sim_backend or spec_task.sim_backend
    if spec_task.kind == "mshab":
        from geohat_data.sim.mshab_env import require_mshab

        # Evaluation loads no expert: only the scene's requirements.
        require_mshab(
            spec_task,
            asset_dir=asset_dir,
            checkpoint_root=checkpoint_root,
            sim_backend=backend,
            need_expert=False,
        )
    policy = load_policy(checkpoint, device=device, use_ema=use_ema)
    configure_sampling(policy, n_action_steps, noise_scale, base_replan_steps)
    spec_task = task_for_policy(spec_task, policy)
    _check_task_fits(spec_task, policy)
    policy_info = policy.describe()

    seeds = eval_seeds(runs, episodes, seed_offset)
    if not allow_seen_seeds:
        _refuse_seen_seeds(policy, seeds, checkpoint)

    spec = rollout_spec_for_task(
        spec_task, asset_dir=asset_dir, checkpoint_root=checkpoint_root, sim_backend=sim_backend
    )
    vdir = None
    if save_videos:
        vdir = Path(video_dir) if video_dir else Path(checkpoint).resolve().parent / "eval_videos"
    cfg = _RolloutConfig(
        checkpoint=str(checkpoint),
        spec=spec,
        max_steps=int(max_steps) if max_steps is not None else spec_task.max_steps,
        depth_noise_mm=float(depth_noise_mm),
        depth_dropout=float(depth_dropout),
        video_dir=str(vdir) if vdir else None,
        use_ema=use_ema,
        n_action_steps=policy.n_action_steps,
        noise_scale=policy.noise_scale,
        base_replan_steps=policy.base_replan_steps,
    )
    todo = [
        EvalJob(r, k, s, video=(r == 0 and k < save_videos))
        for r, run in enumerate(seeds)
        for k, s in enumerate(run)
    ]

    if ray is not None:
        from geohat_data.cluster import plan_ray_batching

        batch, ray = plan_ray_batching(spec, workers, num_envs, ray)
        if batch.num_envs > 1:
            raise ValueError(
                "evaluate --ray runs the CPU sim, one env per actor (--sim-backend cpu)"
            )
        workers, n_envs = max(1, batch.workers), 1
    else:
        workers, n_envs = _layout(spec_task, spec, backend, workers, num_envs, allow_uneven_scenes)
    workers = min(workers, len(todo))
    results: list[EpisodeResult] = []
    predict_s: list[float] = []
    bar = tqdm(
        total=len(todo),
        desc=f"evaluate {spec_task.name}",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )

    def handle(result: EpisodeResult) -> None:
        results.append(result)
        bar.update(1)
        bar.set_postfix(success=f"{100 * np.mean([r.success for r in results]):.0f}%")

    try:
        if workers <= 0:
            env_steps = _run_in_process(cfg, policy, n_envs, todo, handle, predict_s.append)
        else:
            del policy  # each worker loads its own copy
            _run_with_workers(cfg, workers, todo, handle, predict_s.append, ray)
            env_steps = None
    finally:
        bar.close()
    if env_steps is None:
        env_steps = int(sum(r.steps for r in results))

    results.sort(key=lambda r: (r.run, r.index))
    per_run = [float(np.mean([r.success for r in results if r.run == run])) for run in range(runs)]
    report = EvalReport(
        split=spec_task.split,
        task=spec_task.name,
        checkpoint=str(checkpoint),
        episodes=episodes,
        runs=runs,
        seed_offset=int(seed_offset),
        max_steps=cfg.max_steps,
        depth_noise_mm=cfg.depth_noise_mm,
        depth_dropout=cfg.depth_dropout,
        per_run=per_run,
        mean=float(np.mean(per_run)),
        std=float(np.std(per_run)),
        results=results,
        env_steps=int(env_steps),
        wall_s=time.perf_counter() - t0,
        predict_ms=1000 * float(np.mean(predict_s)) if predict_s else None,
        predictions=len(predict_s),
        policy=policy_info,
        videos=[r.video for r in results if r.video],
        aux_rmse=_aux_rmse(results, policy_info.get("aux_targets") or []),
    )
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(report.to_dict(), indent=2))
    return report


def _aux_rmse(results: list[EpisodeResult], names: list[str]) -> dict[str, dict[str, float]] | None:
    """Per-target RMSE of the auxiliary head over all predictions, over those of the
    successful and of the failed episodes, and over each episode's first prediction (a group
    without predictions is left out)."""
    scored = [r for r in results if r.aux_sq_err is not None and r.aux_predictions]
    if not scored or len(names) != len(scored[0].aux_sq_err or []):
        return None
    out: dict[str, dict[str, float]] = {}
    for group, keep in (("all", None), ("success", True), ("failure", False)):
        rs = [r for r in scored if keep is None or r.success == keep]
        if rs:
            sq = np.sum([r.aux_sq_err for r in rs], axis=0) / sum(r.aux_predictions for r in rs)
            out[group] = {n: float(np.sqrt(v)) for n, v in zip(names, sq, strict=True)}
    first = np.mean([r.aux_first_sq_err for r in scored], axis=0)
    out["first"] = {n: float(np.sqrt(v)) for n, v in zip(names, first, strict=True)}
    return out


def _refuse_seen_seeds(policy: Any, seeds: list[list[int]], checkpoint: Any) -> None:
    """ValueError when an evaluation seed was a training episode's seed."""
    trained = policy.training_seeds()
    seen = set().union(*trained.values()) if trained else set()
    overlap = sorted(seen & {s for run in seeds for s in run})
    if overlap:
        raise ValueError(
            f"evaluation seeds {overlap[:5]}{'...' if len(overlap) > 5 else ''} were used for "
            f"training episodes of {checkpoint}; choose another seed_offset"
        )


def _layout(
    task: Any,
    spec: Any,
    backend: str,
    workers: int | None,
    num_envs: int | None,
    allow_uneven_scenes: bool,
) -> tuple[int, int]:
    """(workers, envs per batch) as `runtime.plan_env_batching` lays them out, MS-HAB batches
    fitted to the task plan's scenes (an uneven allowed one warns)."""
    from geohat_data.sim.runtime import plan_env_batching

    batch = plan_env_batching(task, backend, workers, num_envs)
    n_envs = batch.num_envs
    if spec.episode_planner and batch.in_process and n_envs > 1:
        from geohat_data.sim.mshab_env import fit_batch_to_scenes

        n_envs, warning = fit_batch_to_scenes(
            spec, n_envs, requested=num_envs is not None, allow_uneven=allow_uneven_scenes
        )
        if warning:
            warnings.warn(warning, stacklevel=3)
    return batch.workers, n_envs


def check_evaluation(
    checkpoint: str | Path,
    task: str | Any,
    *,
    episodes: int,
    workers: int | None = None,
    num_envs: int | None = None,
    sim_backend: str | None = None,
    asset_dir: str | Path | None = None,
    checkpoint_root: str | Path | None = None,
    split: str | None = None,
    allow_uneven_scenes: bool = False,
) -> Any:
    """`evaluate --check`: the run's plan (`runtime.plan_run`, without the MS-HAB expert, which
    evaluation never loads) plus whether the checkpoint fits the task (state, actions,
    cameras). Nothing is built."""
    from geohat_data.sim.runtime import plan_run
    from geohat_data.sim.tasks import get_task
    from geohat_data.training.checkpoint import CheckpointError, load_policy

    spec_task = (get_task(task) if isinstance(task, str) else task).with_split(split)
    plan = plan_run(
        spec_task,
        need_expert=False,
        episodes=episodes,
        workers=workers,
        num_envs=num_envs,
        sim_backend=sim_backend,
        asset_dir=asset_dir,
        checkpoint_root=checkpoint_root,
        allow_uneven_scenes=allow_uneven_scenes,
    )
    try:
        _check_task_fits(spec_task, load_policy(checkpoint, device="cpu"))
    except (CheckpointError, ValueError) as exc:
        plan.errors.append(f"checkpoint {checkpoint}: {exc}")
    return plan
