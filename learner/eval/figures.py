"""PNG figures in the style of the paper's Fig. 5 (reconstructions), Fig. 6
(latent space) and Fig. 7 (interpolation), plus a plain plot of generated
trajectories.

All functions render with the non-interactive Agg backend, write the PNG
atomically (temporary file in the target directory, then ``os.replace``),
create missing parent directories and close their figure.

Trajectories are ``(T, d)`` position arrays.  ``d == 2`` is drawn as is;
``d > 2`` is projected onto the first two principal components of the
reference set (:func:`pca_2d`); ``d == 1`` is drawn against the time step.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable, Sequence

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from common.atomic import atomic_write  # noqa: E402
from learner.eval.scores import as_trajectory_list  # noqa: E402

__all__ = [
    "pca_2d",
    "PCA2D",
    "plot_reconstructions",
    "plot_latent",
    "plot_interpolation",
    "plot_generated",
]

DPI = 120
_TAB10 = plt.get_cmap("tab10")


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


class PCA2D:
    """Projection onto the first two principal components of a fitted set.

    Call it on any array whose last axis has ``d`` entries; returns the same
    leading shape with a last axis of 2.  Attributes: ``mean`` (d,),
    ``components`` (2, d, orthonormal rows), ``explained_variance`` (2,) and
    ``explained_variance_ratio`` (2,).
    """

    def __init__(self, mean: np.ndarray, components: np.ndarray, variance: np.ndarray, total: float):
        self.mean = mean
        self.components = components
        self.explained_variance = variance
        self.explained_variance_ratio = variance / total if total > 0 else np.zeros_like(variance)

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def __call__(self, x) -> np.ndarray:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim < 1 or arr.shape[-1] != self.dim:
            raise ValueError(f"PCA was fitted on {self.dim}-dimensional points, got shape {arr.shape}")
        return (arr - self.mean) @ self.components.T


def pca_2d(fit_points) -> PCA2D:
    """Fit a 2-component PCA (numpy eigendecomposition) and return the projector.

    ``fit_points`` is an ``(n, d)`` array with ``d >= 2``, or a sequence of
    ``(T_i, d)`` trajectories whose points are pooled.  Rows with non-finite
    values are ignored.  Component signs are fixed so that each component's
    largest-magnitude entry is positive (deterministic output).
    """
    if isinstance(fit_points, np.ndarray) and fit_points.dtype != object:
        pts = np.asarray(fit_points, dtype=np.float64)
        if pts.ndim != 2:
            raise ValueError(f"fit_points must have shape (n, d), got shape {pts.shape}")
    else:
        trajs = _traj_list(fit_points, "fit_points")
        pts = np.concatenate(trajs, axis=0)
    if pts.shape[1] < 2:
        raise ValueError(f"pca_2d needs d >= 2, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] < 1:
        raise ValueError("fit_points has no finite rows")
    mean = pts.mean(axis=0)
    centered = pts - mean
    scatter = centered.T @ centered / max(1, pts.shape[0])
    evals, evecs = np.linalg.eigh(scatter)  # ascending
    order = np.argsort(evals)[::-1]
    evals = np.clip(evals[order], 0.0, None)
    evecs = evecs[:, order]
    comps = evecs[:, :2].T.copy()
    for c in comps:
        if c[np.argmax(np.abs(c))] < 0:
            c *= -1.0
    return PCA2D(mean, comps, evals[:2].copy(), float(evals.sum()))


def _traj_list(trajs, name: str, dim: int | None = None) -> list[np.ndarray]:
    """Plots take what the scores take, except that a gap (NaN) in a trajectory is drawn as one."""
    return as_trajectory_list(trajs, name, dim, finite=False)


def _modes_array(modes, n: int, name: str = "modes") -> np.ndarray | None:
    if modes is None:
        return None
    m = np.asarray(modes)
    if m.ndim != 1 or m.shape[0] != n:
        raise ValueError(f"{name} must have shape ({n},), got shape {m.shape}")
    if n and not np.issubdtype(m.dtype, np.integer):
        raise ValueError(f"{name} must hold integers, got dtype {m.dtype}")
    if n and m.min() < 0:
        raise ValueError(f"{name} must be non-negative, got minimum {m.min()}")
    return m.astype(np.int64)


def _mode_name(mode_names, m: int) -> str:
    if mode_names is not None and m < len(mode_names):
        return str(mode_names[m])
    return f"mode {m}"


def _check_mode_names(mode_names, modes: np.ndarray | None) -> None:
    if mode_names is None or modes is None:
        return
    if isinstance(mode_names, str):
        raise ValueError("mode_names must be a list of names, not a single string")
    top = int(modes.max()) if modes.size else -1
    if top >= len(mode_names):
        raise ValueError(f"modes go up to {top} but only {len(mode_names)} mode_names were given")


LEGEND_MAX = 12
"""More distinct labels than this get a colorbar instead of a legend."""


def _colour(i: int):
    return _TAB10(i % 10)


def _projector(trajs: list[np.ndarray], project: Callable | None):
    """Map a (T, d) trajectory to plot coordinates (x, y) and return axis labels."""
    d = trajs[0].shape[1]
    if project is not None:
        return (lambda t: _split(np.asarray(project(t)))), ("PC 1", "PC 2")
    if d == 1:
        return (lambda t: (np.arange(t.shape[0]), t[:, 0])), ("step", "x")
    if d == 2:
        return (lambda t: (t[:, 0], t[:, 1])), ("x", "y")
    pca = pca_2d(trajs)
    r = pca.explained_variance_ratio
    return (lambda t: _split(pca(t))), (f"PC 1 ({100 * r[0]:.0f}%)", f"PC 2 ({100 * r[1]:.0f}%)")


def _split(p: np.ndarray):
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"projection must return (T, 2) points, got shape {p.shape}")
    return p[:, 0], p[:, 1]


def _finish(ax, title: str, labels: tuple[str, str], equal: bool) -> None:
    ax.set_title(title)
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    if equal:
        ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.25)


@contextmanager
def new_figure(path, *args, **subplots_kw):
    """``plt.subplots(*args, **subplots_kw)`` for a ``with`` block: yields (fig, axes); the figure
    is saved atomically to ``path`` when the block ends cleanly and closed either way."""
    fig, axes = plt.subplots(*args, **subplots_kw)
    try:
        yield fig, axes
    except BaseException:
        plt.close(fig)
        raise
    _save(fig, path)


def _save(fig, path) -> None:
    """Write ``fig`` as PNG to ``path`` atomically and close it."""
    try:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=DPI, bbox_inches="tight"))
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------
# figures
# ---------------------------------------------------------------------------


def plot_reconstructions(
    path,
    gts: Sequence[np.ndarray],
    recons: Sequence[np.ndarray],
    modes,
    mode_names,
    title: str,
    *,
    per_mode: int = 3,
    project: Callable | None = None,
) -> None:
    """Ground truths (thin grey dashed) with their reconstructions coloured by mode.

    ``recons[i]`` is the reconstruction of ``gts[i]``; ``modes`` (N,) gives
    each pair's expert mode (``None``: one colour).  At most ``per_mode``
    pairs per mode are drawn (the first ones).  For ``d > 2`` the PCA is
    fitted on ``gts`` unless ``project`` is given.
    """
    g = _traj_list(gts, "gts")
    r = _traj_list(recons, "recons", g[0].shape[1])
    if len(r) != len(g):
        raise ValueError(f"recons has {len(r)} trajectories but gts has {len(g)}")
    m = _modes_array(modes, len(g))
    _check_mode_names(mode_names, m)
    if per_mode < 1:
        raise ValueError(f"per_mode must be >= 1, got {per_mode}")

    keys = m if m is not None else np.zeros(len(g), dtype=np.int64)
    chosen: list[int] = []
    for mode in np.unique(keys):
        chosen.extend(np.flatnonzero(keys == mode)[:per_mode].tolist())
    chosen.sort()

    xy, labels = _projector(g, project)
    with new_figure(path, figsize=(6.4, 5.2)) as (fig, ax):
        handles = [Line2D([], [], color="0.45", lw=0.9, ls="--", label="ground truth")]
        seen_modes = set()
        for i in chosen:
            mode = int(keys[i])
            colour = _colour(mode) if m is not None else _colour(0)
            gx, gy = xy(g[i])
            ax.plot(gx, gy, color="0.45", lw=0.9, ls="--", zorder=1)
            rx, ry = xy(r[i])
            ax.plot(rx, ry, color=colour, lw=1.6, alpha=0.9, zorder=2)
            ax.plot(gx[:1], gy[:1], "o", color="0.2", ms=3, zorder=3)
            if mode not in seen_modes:
                seen_modes.add(mode)
                name = _mode_name(mode_names, mode) if m is not None else "reconstruction"
                handles.append(Line2D([], [], color=colour, lw=1.6, label=name))
        _finish(ax, title, labels, equal=g[0].shape[1] >= 2)
        ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.8)


def plot_latent(
    path,
    means,
    modes,
    mode_names,
    title: str,
    *,
    seed: int = 0,
) -> None:
    """Scatter of encoder means coloured by mode (``k > 2``: PCA; ``k == 1``: y jitter)."""
    z = np.asarray(means, dtype=np.float64)
    if z.ndim != 2 or z.shape[0] < 1 or z.shape[1] < 1:
        raise ValueError(f"means must have shape (n, k) with n, k >= 1, got shape {z.shape}")
    m = _modes_array(modes, z.shape[0])
    _check_mode_names(mode_names, m)
    k = z.shape[1]
    if k == 1:
        rng = np.random.default_rng(seed)
        x, y = z[:, 0], rng.uniform(-1.0, 1.0, size=z.shape[0])
        labels = ("z", "jitter")
    elif k == 2:
        x, y = z[:, 0], z[:, 1]
        labels = ("z[0]", "z[1]")
    else:
        pca = pca_2d(z)
        p = pca(z)
        x, y = p[:, 0], p[:, 1]
        rr = pca.explained_variance_ratio
        labels = (f"PC 1 ({100 * rr[0]:.0f}%)", f"PC 2 ({100 * rr[1]:.0f}%)")

    with new_figure(path, figsize=(6.0, 5.2)) as (fig, ax):
        size = 14 if z.shape[0] <= 2000 else 6
        if m is None:
            ax.scatter(x, y, s=size, color=_colour(0), alpha=0.7, linewidths=0, label="encoder mean")
        else:
            for mode in np.unique(m):
                sel = m == mode
                ax.scatter(
                    x[sel], y[sel], s=size, color=_colour(int(mode)), alpha=0.7, linewidths=0,
                    label=_mode_name(mode_names, int(mode)),
                )
        _finish(ax, title, labels, equal=k >= 2)
        if k == 1:
            ax.set_yticks([])
        ax.legend(loc="best", fontsize=8, framealpha=0.8, markerscale=1.5)


def _fmt_vec(v: np.ndarray, limit: int = 4) -> str:
    body = ", ".join(f"{x:.2f}" for x in v[:limit])
    return "[" + body + (", ..." if v.shape[0] > limit else "") + "]"


def plot_interpolation(
    path,
    trajs: Sequence[np.ndarray],
    alphas: Sequence[float],
    title: str,
    z1=None,
    z2=None,
    *,
    project: Callable | None = None,
) -> None:
    """One trajectory per interpolation weight, coloured by alpha (viridis) with a colorbar.

    ``trajs[i]`` was generated from ``(1 - alphas[i]) * z1 + alphas[i] * z2``;
    ``z1``/``z2`` (optional, 1-D, same shape) are printed under the title.
    """
    t = _traj_list(trajs, "trajs")
    a = np.asarray(alphas, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] != len(t):
        raise ValueError(f"alphas must have shape ({len(t)},), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("alphas must be finite")
    zs = []
    for name, z in (("z1", z1), ("z2", z2)):
        if z is not None:
            zz = np.asarray(z, dtype=np.float64)
            if zz.ndim != 1 or zz.shape[0] < 1:
                raise ValueError(f"{name} must be a 1-D latent vector, got shape {zz.shape}")
            zs.append(zz)
    if len(zs) == 2 and zs[0].shape != zs[1].shape:
        raise ValueError(f"z1 and z2 must have the same shape, got {zs[0].shape} and {zs[1].shape}")

    lo, hi = float(a.min()), float(a.max())
    if lo == hi:
        lo, hi = lo - 0.5, hi + 0.5
    if lo >= 0.0 and hi <= 1.0:
        lo, hi = 0.0, 1.0
    norm = Normalize(vmin=lo, vmax=hi)
    cmap = plt.get_cmap("viridis")

    xy, labels = _projector(t, project)
    with new_figure(path, figsize=(6.8, 5.2)) as (fig, ax):
        for traj, alpha in sorted(zip(t, a), key=lambda p: p[1]):
            x, y = xy(traj)
            ax.plot(x, y, color=cmap(norm(alpha)), lw=1.6)
            ax.plot(x[:1], y[:1], "o", color=cmap(norm(alpha)), ms=3)
        full_title = title
        if z1 is not None or z2 is not None:
            parts = []
            if z1 is not None:
                parts.append("z1=" + _fmt_vec(np.asarray(z1, dtype=np.float64)))
            if z2 is not None:
                parts.append("z2=" + _fmt_vec(np.asarray(z2, dtype=np.float64)))
            full_title = f"{title}\n" + "  ".join(parts)
        _finish(ax, full_title, labels, equal=t[0].shape[1] >= 2)
        sm = ScalarMappable(norm=norm, cmap=cmap)
        sm.set_array(a)
        cbar = fig.colorbar(sm, ax=ax)
        cbar.set_label("alpha (z1 -> z2)")


def plot_generated(
    path,
    trajs: Sequence[np.ndarray],
    labels: Sequence[str] | None,
    title: str,
    *,
    project: Callable | None = None,
) -> None:
    """Generated trajectories, one colour per distinct label (tab10, first-seen order). Up to
    ``LEGEND_MAX`` labels get a legend; beyond that the colour runs along a colormap in label order
    with a colorbar, so the plot stays readable for any number of codes."""
    t = _traj_list(trajs, "trajs")
    if labels is None:
        labels = ["generated"] * len(t)
    if isinstance(labels, str):
        raise ValueError("labels must be a list with one label per trajectory, not a single string")
    labels = [str(x) for x in labels]
    if len(labels) != len(t):
        raise ValueError(f"labels has {len(labels)} entries but trajs has {len(t)} trajectories")
    order: dict[str, int] = {}
    for lab in labels:
        order.setdefault(lab, len(order))

    xy, ax_labels = _projector(t, project)
    with new_figure(path, figsize=(6.4, 5.2)) as (fig, ax):
        alpha = 0.9 if len(t) <= 50 else 0.5
        many = len(order) > LEGEND_MAX
        cmap = matplotlib.colormaps["viridis"]
        for traj, lab in zip(t, labels):
            x, y = xy(traj)
            colour = cmap(order[lab] / max(1, len(order) - 1)) if many else _colour(order[lab])
            ax.plot(x, y, color=colour, lw=1.2, alpha=alpha)
            ax.plot(x[:1], y[:1], "o", color=colour, ms=2.5)
        _finish(ax, title, ax_labels, equal=t[0].shape[1] >= 2)
        if many:
            bar = fig.colorbar(ScalarMappable(Normalize(0, len(order) - 1), cmap), ax=ax, fraction=0.046, pad=0.04)
            bar.set_label(f"code index (0 = {list(order)[0]}, {len(order) - 1} = {list(order)[-1]})", fontsize=7)
        else:
            handles = [Line2D([], [], color=_colour(i), lw=1.6, label=lab) for lab, i in order.items()]
            ax.legend(handles=handles, loc="best", fontsize=8, framealpha=0.8)


def plot_paths(path, paths: Sequence[np.ndarray], labels, mode_names, background: Callable | None, title: str) -> None:
    """Paths (their first two position dimensions; NaN rows skipped) coloured by mode label
    (-1 or a negative label: grey, "none"), over ``background(ax)`` where the task draws one (the
    maze's walls)."""
    t = [np.asarray(p, dtype=np.float64) for p in paths]
    labels = None if labels is None else np.asarray(labels, dtype=np.int64)
    with new_figure(path, figsize=(5.6, 5.6)) as (fig, ax):
        if background is not None:
            background(ax)
        alpha = 0.8 if len(t) <= 50 else 0.45
        for i, p in enumerate(t):
            p = p[np.all(np.isfinite(p), axis=1)]
            m = -1 if labels is None else int(labels[i])
            ax.plot(p[:, 0], p[:, 1] if p.shape[1] > 1 else np.zeros(len(p)),
                    color=_colour(m) if m >= 0 else "0.4", lw=0.8, alpha=alpha)
        if labels is not None:
            names = list(mode_names or [])
            handles = [Line2D([], [], color=_colour(m), lw=1.6, label=f"{_mode_name(names, m)} ({int(np.sum(labels == m))})")
                       for m in range(max(len(names), int(labels.max(initial=-1)) + 1))]
            if np.any(labels < 0):
                handles.append(Line2D([], [], color="0.4", lw=1.6, label=f"none ({int(np.sum(labels < 0))})"))
            ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.8)
        ax.set_title(title, fontsize=9)


def plot_quality_curve(path, rows: Sequence[dict], title: str) -> None:
    """The in-training evaluations over iterations: precision and the smallest mode's share (left
    axis, 0-1), S-MSE and R-MSE (right axis, log scale), each where the rows have it."""
    its = np.array([r["iteration"] for r in rows], dtype=np.float64)
    with new_figure(path, figsize=(7, 4)) as (fig, ax):
        right = ax.twinx()
        for key, axis, style in (("precision", ax, "-"), ("min_mode_share", ax, "--"),
                                 ("s_mse", right, ":"), ("r_mse", right, "-.")):
            v = np.array([r.get(key, np.nan) for r in rows], dtype=np.float64)
            if np.any(np.isfinite(v)):
                axis.plot(its, v, style, marker=".", label=key)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("iteration")
        ax.set_ylabel("share")
        right.set_ylabel("MSE")
        if any(np.isfinite(r.get("s_mse", np.nan)) and r.get("s_mse", 0) > 0 for r in rows):
            right.set_yscale("log")
        handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
        ax.legend(handles=handles, fontsize=7, loc="center right")
        ax.set_title(title, fontsize=9)
        ax.grid(True, alpha=0.25)
