"""Decoded motion out: generated manifold trajectories -> poses -> BVH files, a stick-figure strip
(like the paper's Fig. 8) and the trajectories on the manifold in 2-D (PCA, like Fig. 4c).
Also the cadence (dominant frequency of the decoded hip angle) used to check interpolation."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.motion_data import write_bvh  # noqa: E402
from common.pose import BONES, dominant_frequency, forward_kinematics, hip_flexion  # noqa: E402
from learner.eval import figures  # noqa: E402


def episode_length(traj: np.ndarray) -> int:
    """Frames before the trajectory starts repeating its last point (how rollouts pad ended
    episodes)."""
    t = np.asarray(traj)
    n = len(t)
    while n > 2 and np.array_equal(t[n - 1], t[n - 2]):
        n -= 1
    return n


def cadence_hz(poses: np.ndarray, fps: float) -> float | None:
    """Dominant frequency of the left hip's flexion angle (gait cycles per second); None when the
    clip is shorter than 8 frames."""
    if len(poses) < 8:
        return None
    return dominant_frequency(hip_flexion(poses), fps)


def plot_stick_strip(path, clips: Sequence[np.ndarray], labels: Sequence[str], *, frames: int = 3,
                     title: str = "") -> None:
    """One column per clip, ``frames`` evenly spaced frames per column, side view (forward = right)."""
    n = len(clips)
    with figures.new_figure(path, frames, n, figsize=(1.6 * n + 0.4, 2.2 * frames), squeeze=False) as (fig, axes):
        for c, (poses, lab) in enumerate(zip(clips, labels)):
            pick = np.linspace(0, len(poses) - 1, frames + 2)[1:-1].round().astype(int)
            pos = forward_kinematics(np.asarray(poses)[pick], with_end_sites=True)
            for r, p in enumerate(pos):
                ax = axes[r, c]
                for a, b in BONES:
                    ax.plot([p[a, 2], p[b, 2]], [p[a, 1], p[b, 1]], "-", color="0.15", lw=1.6)
                for a, tip in zip((10, 11, 15, 20, 21), range(22, 27)):   # bones to the end sites
                    ax.plot([p[a, 2], p[tip, 2]], [p[a, 1], p[tip, 1]], "-", color="0.15", lw=1.6)
                ax.plot(p[1::3, 2], p[1::3, 1], ".", color="tab:red", ms=2)
                ax.set_xlim(-0.9, 0.9)
                ax.set_ylim(-0.05, 1.85)
                ax.set_aspect("equal")
                ax.set_xticks([])
                ax.set_yticks([])
                if r == 0:
                    ax.set_title(lab, fontsize=7)
                if c == 0:
                    ax.set_ylabel(f"frame {pick[r]}", fontsize=7)
        if title:
            fig.suptitle(title, fontsize=9)
        fig.tight_layout()


def plot_manifold(path, generated: Sequence[np.ndarray], labels: Sequence[str], experts: Sequence[np.ndarray],
                  expert_modes: np.ndarray | None, mode_names: Sequence[str] | None, title: str) -> None:
    """Expert trajectories (light, coloured by mode) and generated ones (dark) on the manifold's
    first two principal components (fitted on the experts)."""
    pca = figures.pca_2d(list(experts))
    r = pca.explained_variance_ratio
    with figures.new_figure(path, figsize=(6.4, 5.2)) as (fig, ax):
        for i, e in enumerate(experts):
            m = int(expert_modes[i]) if expert_modes is not None else 0
            xy = pca(e)
            ax.plot(xy[:, 0], xy[:, 1], color=figures._colour(m), lw=0.6, alpha=0.25)
        cmap = plt.get_cmap("viridis")
        for k, (g, lab) in enumerate(zip(generated, labels)):
            xy = pca(g)
            ax.plot(xy[:, 0], xy[:, 1], color=cmap(k / max(1, len(generated) - 1)), lw=1.6, label=lab)
        if expert_modes is not None and mode_names:
            for m, name in enumerate(mode_names):
                ax.plot([], [], color=figures._colour(m), lw=2, alpha=0.5, label=f"expert: {name}")
        ax.set_title(title)
        ax.set_xlabel(f"PC 1 ({100 * r[0]:.0f}%)")
        ax.set_ylabel(f"PC 2 ({100 * r[1]:.0f}%)")
        ax.grid(True, alpha=0.25)
        ax.legend(fontsize=7, loc="best", framealpha=0.8)


def write_motion_outputs(task, positions: np.ndarray, z: np.ndarray, out: Path, *, title: str) -> dict:
    """Decode each generated trajectory, write ``out-<k>.bvh``, ``out-strip.png`` and
    ``out-manifold.png``; returns paths and per-clip cadence/length."""
    fps = task.motion.fps
    clips, lengths, cadences, bvhs = [], [], [], []
    for k, traj in enumerate(positions):
        n = episode_length(traj)
        poses = task.motion.to_poses(np.asarray(traj)[:n])
        clips.append(poses)
        lengths.append(n)
        cadences.append(cadence_hz(poses, fps))
        bvhs.append(str(write_bvh(out.parent / f"{out.name}-{k}.bvh", poses, fps=fps)))
    labels = [f"z={np.array2string(zz, precision=2, separator=',')}" for zz in z]
    strip = out.parent / f"{out.name}-strip.png"
    plot_stick_strip(strip, clips, labels, title=title)
    info = {"bvh": bvhs, "strip_png": str(strip), "frames": lengths, "fps": fps, "cadence_hz": cadences}
    if task.motion.manifold is not None:
        man = out.parent / f"{out.name}-manifold.png"
        plot_manifold(man, [np.asarray(t)[:n] for t, n in zip(positions, lengths)], labels,
                      task.train.positions[:: max(1, task.train.num_trajectories // 60)],
                      None if task.train.modes is None else task.train.modes[:: max(1, task.train.num_trajectories // 60)],
                      task.train.mode_names, title)
        info["manifold_png"] = str(man)
    return info
