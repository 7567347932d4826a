"""Render one stored episode for a person: an MP4 of both cameras (RGB and coloured PointMap
depth side by side) and a PNG contact sheet (RGB, depth, validity at evenly spaced steps, and
every action dimension over time)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geohat_data.episode import Episode
from geohat_data.store.reader import open_store


def depth_colors(
    pointmap: np.ndarray, valid: np.ndarray, scale: float, max_depth_m: float
) -> np.ndarray:
    """(T, H, W, 3) uint8: depth (z / scale, metres) through a perceptual colormap; invalid black."""
    from matplotlib import colormaps

    depth_m = pointmap[..., 2] / scale
    norm = np.clip(depth_m / max_depth_m, 0.0, 1.0)
    rgb = (colormaps["turbo"](norm)[..., :3] * 255).astype(np.uint8)
    rgb[~valid] = 0
    return rgb


def _video_frames(ep: Episode, scale: float, max_depth_m: float, upscale: int) -> np.ndarray:
    tiles = []
    for cam in ep.cameras.values():
        tiles.append(cam.rgb)
        tiles.append(depth_colors(cam.pointmap, cam.pointmap_valid, scale, max_depth_m))
    frames = np.concatenate(tiles, axis=2)  # cameras side by side
    return frames.repeat(upscale, axis=1).repeat(upscale, axis=2)


def render_episode(
    path: str | Path,
    episode: int,
    out_dir: str | Path,
    *,
    fps: int | None = None,
    sheet_steps: int = 8,
    upscale: int = 2,
) -> dict[str, Path]:
    """Write `<store>_ep<N>.mp4` and `<store>_ep<N>.png` into out_dir; returns their paths."""
    import imageio.v2 as imageio
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    store = open_store(path)
    ep = store.load_episode(episode)
    pm = store.attrs["pointmap"]
    scale, max_depth = float(pm["scale"]), float(pm["valid_depth_m"][1])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{store.path.stem}_ep{episode}"
    fps = fps or int(round(store.attrs.get("control_hz", 10)))

    video = out_dir / f"{stem}.mp4"
    frames = _video_frames(ep, scale, max_depth, upscale)
    # libx264 wants even sizes; macro_block_size=1 keeps ours as they are.
    imageio.mimwrite(video, list(frames), fps=fps, codec="libx264", quality=8, macro_block_size=1)

    steps = np.unique(
        np.linspace(0, ep.length - 1, num=min(sheet_steps, ep.length)).round().astype(int)
    )
    cams = list(ep.cameras)
    cols = 3 * len(cams)
    fig = plt.figure(figsize=(1.6 * cols, 1.6 * len(steps) + 3.2), dpi=100)
    grid = fig.add_gridspec(len(steps) + 2, cols)
    for r, t in enumerate(steps):
        for c, cam in enumerate(cams):
            frames_c = ep.cameras[cam]
            images = (
                frames_c.rgb[t],
                depth_colors(
                    frames_c.pointmap[t : t + 1],
                    frames_c.pointmap_valid[t : t + 1],
                    scale,
                    max_depth,
                )[0],
                frames_c.pointmap_valid[t],
            )
            for k, (img, label) in enumerate(zip(images, ("rgb", "depth", "valid"), strict=True)):
                ax = fig.add_subplot(grid[r, 3 * c + k])
                ax.imshow(
                    img,
                    cmap="gray" if label == "valid" else None,
                    vmin=0,
                    vmax=1 if label == "valid" else None,
                )
                ax.set_xticks([])
                ax.set_yticks([])
                if r == 0:
                    ax.set_title(f"{cam} {label}", fontsize=8)
                if c == 0 and k == 0:
                    ax.set_ylabel(f"t={t}", fontsize=8)
    ax = fig.add_subplot(grid[len(steps) :, :])
    names = store.embodiment.action_names
    for d in range(ep.action.shape[1]):
        ax.plot(ep.action[:, d], label=names[d] if d < len(names) else str(d), linewidth=1)
    success = ep.meta.get("success_step")
    if success is not None:
        ax.axvline(success, color="k", linestyle="--", linewidth=1, label="first success")
    ax.set_xlabel("step")
    ax.set_ylabel("action")
    ax.legend(fontsize=6, ncol=7, loc="upper center", bbox_to_anchor=(0.5, -0.25))
    fig.suptitle(
        f"{store.path.name} episode {episode} ({ep.length} steps, task {store.attrs['task']})",
        fontsize=10,
    )
    fig.tight_layout()
    sheet = out_dir / f"{stem}.png"
    fig.savefig(sheet)
    plt.close(fig)
    return {"video": video, "sheet": sheet}
