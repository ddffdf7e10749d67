"""Decoded motion out: generated manifold trajectories -> poses -> BVH files, a stick-figure strip
(like the paper's Fig. 8) and the trajectories on the manifold in 2-D (PCA, like Fig. 4c).
Also the cadence (dominant frequency of the decoded hip angle) used to check interpolation, and
the gait judge behind motion's precision: a decoded clip is precise when its cadence, hip swing,
knee and elbow flexion lie within the range of its nearest gait's held-out clips."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.motion_data import write_bvh  # noqa: E402
from common.pose import BONES, JOINT_NAMES, OFFSETS, dominant_frequency, forward_kinematics, hip_flexion  # noqa: E402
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


GAIT_STATS: tuple[str, ...] = ("cadence_hz", "hip_swing_rad", "knee_peak_rad", "elbow_flexion_rad")
"""What the gait judge measures on a decoded clip (:func:`gait_stats`)."""
GAIT_PERCENTILES = (1.0, 99.0)
GAIT_WIDEN = 0.2
"""A clip is precise when every statistic lies within these percentiles of its nearest gait's
held-out clips, the range widened on each side by ``GAIT_WIDEN`` of its span (see
:func:`judge_gaits`). Measured on the procedural clips (256 held out): unwidened, fresh clips of
the same generator passed 0.78 of the time (the tails of 128 clips a gait are noisy), widened by
0.1 0.92, by 0.2 0.96; the gaits' ranges stay far apart (walking cadence 0.75-1.10 Hz, running
1.24-1.66) and a frozen pose never passes."""
GAIT_SD_MIN = 1e-3
_J = {name: i for i, name in enumerate(JOINT_NAMES)}
LEG_LENGTH = float(np.linalg.norm(OFFSETS[_J["L_Knee"]]) + np.linalg.norm(OFFSETS[_J["L_Ankle"]]))
"""Hip to ankle in the rest pose (m), for :func:`stride_speed`."""


def gait_stats(poses: np.ndarray, fps: float) -> np.ndarray:
    """(4,) statistics of one decoded clip, in the order of :data:`GAIT_STATS`: the cadence (gait
    cycles/s, :func:`cadence_hz`), the left hip's swing (5th to 95th percentile of its flexion,
    rad), the knees' peak flexion (95th percentile of both knees' x rotation, rad) and the elbows'
    mean flexion (mean magnitude of both elbows' y rotation, rad). NaN for a clip shorter than
    8 frames."""
    p = np.asarray(poses, dtype=np.float64)
    if len(p) < 8:
        return np.full(len(GAIT_STATS), np.nan)
    hip = hip_flexion(p)
    knees = p[:, [3 * _J["L_Knee"], 3 * _J["R_Knee"]]]
    elbows = p[:, [3 * _J["L_Elbow"] + 1, 3 * _J["R_Elbow"] + 1]]
    return np.array([dominant_frequency(hip, fps), np.percentile(hip, 95) - np.percentile(hip, 5),
                     np.percentile(knees, 95), np.abs(elbows).mean()])


def stride_speed(cadence: float, hip_swing: float) -> float:
    """An estimate of walking speed (m/s) from the gait alone, since the root's translation is not
    modelled: a foot on the ground moves 2 L sin(swing / 2) against the hip while the body passes
    over it (one step, L = :data:`LEG_LENGTH`), two steps a gait cycle. No flight phase, so a run
    is underestimated; it serves to compare clips of one model, not as a measured speed."""
    return float(4.0 * LEG_LENGTH * np.sin(hip_swing / 2.0) * cadence)


def gait_reference(clips: Sequence[np.ndarray], modes: np.ndarray, fps: float) -> dict[int, dict]:
    """Per gait (mode index): mean, sd (floored at :data:`GAIT_SD_MIN`) and the range
    (:data:`GAIT_PERCENTILES`, widened by :data:`GAIT_WIDEN`) of the statistics of its held-out clips."""
    return gait_reference_from_stats(np.array([gait_stats(c, fps) for c in clips]), modes)


def gait_reference_from_stats(stats: np.ndarray, modes: np.ndarray) -> dict[int, dict]:
    """:func:`gait_reference` from the clips' statistics (K, 4), for a caller that has them."""
    stats = np.asarray(stats, dtype=np.float64).reshape(-1, len(GAIT_STATS))
    modes = np.asarray(modes)
    out = {}
    for k in np.unique(modes):
        s = stats[modes == k]
        s = s[np.all(np.isfinite(s), axis=1)]
        if len(s) == 0:
            raise ValueError(f"gait {int(k)}: no held-out clip of 8 frames or more to judge against")
        lo, hi = np.percentile(s, GAIT_PERCENTILES[0], axis=0), np.percentile(s, GAIT_PERCENTILES[1], axis=0)
        out[int(k)] = {"mean": s.mean(0), "sd": np.maximum(s.std(0), GAIT_SD_MIN),
                       "low": lo - GAIT_WIDEN * (hi - lo), "high": hi + GAIT_WIDEN * (hi - lo), "n": int(len(s))}
    return out


def judge_gaits(stats: np.ndarray, ended: np.ndarray, reference: dict[int, dict]) -> dict:
    """Judge K clips by their statistics (K, 4): each gets the gait whose held-out clips it is
    nearest to (distance standardized by that gait's sd) and is precise when it ran its full
    length (``ended`` False: it did not leave the valid region) and every statistic lies within
    that gait's range (:func:`gait_reference`). Returns ``labels`` (K,), ``precise`` (K,), ``distance``
    (K,) and ``outside`` (K, 4): which statistics fell outside the range."""
    S = np.asarray(stats, dtype=np.float64).reshape(-1, len(GAIT_STATS))
    gaits = sorted(reference)
    d2 = np.stack([(((S - reference[k]["mean"]) / reference[k]["sd"]) ** 2).sum(1) for k in gaits], axis=1)
    d2 = np.where(np.isfinite(d2), d2, np.inf)
    near = np.argmin(d2, axis=1)
    labels = np.array([gaits[c] for c in near], dtype=np.int64)
    lo = np.stack([reference[k]["low"] for k in labels]) if len(S) else np.zeros((0, S.shape[1]))
    hi = np.stack([reference[k]["high"] for k in labels]) if len(S) else np.zeros((0, S.shape[1]))
    outside = ~((S >= lo) & (S <= hi))
    return {"labels": labels, "precise": ~outside.any(axis=1) & ~np.asarray(ended, dtype=bool),
            "distance": np.sqrt(d2[np.arange(len(S)), near]), "outside": outside}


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
