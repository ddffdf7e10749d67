import os

import numpy as np
import pytest

from learner.eval import figures
from learner.eval.figures import pca_2d, plot_generated, plot_interpolation, plot_latent, plot_reconstructions

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _assert_png(path):
    assert os.path.getsize(path) > len(PNG_SIGNATURE)
    with open(path, "rb") as fh:
        assert fh.read(8) == PNG_SIGNATURE
    leftovers = [f for f in os.listdir(os.path.dirname(path)) if f.endswith(".tmp")]
    assert leftovers == []


def _circles(d, n_per_mode=4, t=20, seed=0):
    rng = np.random.default_rng(seed)
    trajs, modes = [], []
    for mode in range(3):
        for _ in range(n_per_mode):
            th = np.linspace(0, 2 * np.pi, t) * (1 if mode % 2 == 0 else -1)
            r = 1.0 + mode
            p = np.zeros((t, d))
            p[:, 0] = r * np.cos(th)
            p[:, 1] = r * np.sin(th)
            if d > 2:
                p[:, 2:] = 0.1 * rng.normal(size=(t, d - 2))
            trajs.append(p + 0.02 * rng.normal(size=p.shape))
            modes.append(mode)
    return trajs, np.array(modes)


@pytest.mark.parametrize("d", [2, 3])
def test_plot_reconstructions_png(tmp_path, d):
    gts, modes = _circles(d)
    recons = [g[:-3] + 0.05 for g in gts]  # stops early
    out = tmp_path / "nested" / "dir" / f"recon_{d}.png"
    plot_reconstructions(out, gts, recons, modes, ["ccw small", "cw mid", "ccw big"], "Reconstructions")
    _assert_png(str(out))
    # modes=None and no names also work, overwriting in place
    plot_reconstructions(str(out), gts, recons, None, None, "Reconstructions")
    _assert_png(str(out))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_plot_latent_png(tmp_path, k):
    rng = np.random.default_rng(1)
    modes = np.repeat(np.arange(3), 20)
    means = rng.normal(size=(60, k)) + modes[:, None]
    out = tmp_path / f"latent_{k}.png"
    plot_latent(out, means, modes, ["left", "straight", "right"], "Latent means")
    _assert_png(str(out))


@pytest.mark.parametrize("d", [2, 3])
def test_plot_interpolation_png(tmp_path, d):
    alphas = list(np.linspace(0, 1, 6))
    base, _ = _circles(d, n_per_mode=1)
    trajs = [(1 - a) * base[0] + a * base[2] for a in alphas]
    out = tmp_path / f"interp_{d}.png"
    plot_interpolation(out, trajs, alphas, "Interpolation", z1=np.zeros(4), z2=np.ones(4))
    _assert_png(str(out))


@pytest.mark.parametrize("d", [2, 3])
def test_plot_generated_png(tmp_path, d):
    trajs, modes = _circles(d, n_per_mode=2)
    labels = [f"sample {m}" for m in modes]
    out = tmp_path / f"gen_{d}.png"
    plot_generated(out, trajs, labels, "Prior samples")
    _assert_png(str(out))


def test_one_dimensional_trajectories_plot_against_step(tmp_path):
    trajs = [np.linspace(0, 1, 10)[:, None], np.linspace(1, 0, 8)[:, None]]
    out = tmp_path / "gen_1d.png"
    plot_generated(out, trajs, ["up", "down"], "1-D")
    _assert_png(str(out))


def test_pca_2d_recovers_plane():
    rng = np.random.default_rng(2)
    coeffs = rng.normal(size=(200, 2)) * [3.0, 1.0]
    basis = np.linalg.qr(rng.normal(size=(5, 2)))[0].T  # 2 orthonormal rows in R^5
    offset = rng.normal(size=5)
    pts = coeffs @ basis + offset
    pca = pca_2d(pts)
    assert pca.explained_variance_ratio.sum() == pytest.approx(1.0, abs=1e-10)
    assert pca.explained_variance_ratio[0] > pca.explained_variance_ratio[1] > 0
    proj = pca(pts)
    assert proj.shape == (200, 2)
    # the projection is an isometry of the plane: pairwise distances are kept
    d_orig = np.linalg.norm(pts[:, None] - pts[None], axis=2)
    d_proj = np.linalg.norm(proj[:, None] - proj[None], axis=2)
    np.testing.assert_allclose(d_proj, d_orig, atol=1e-9)
    # components span the plane
    np.testing.assert_allclose(np.abs(np.linalg.det(pca.components @ basis.T)), 1.0, atol=1e-10)
    # works on batched input and on a list of trajectories
    assert pca(pts.reshape(20, 10, 5)).shape == (20, 10, 2)
    pca_list = pca_2d([pts[:50], pts[50:]])
    np.testing.assert_allclose(pca_list(pts), proj, atol=1e-9)


def test_pca_2d_noisy_plane_mostly_explained():
    rng = np.random.default_rng(3)
    pts = np.zeros((300, 3))
    pts[:, :2] = rng.normal(size=(300, 2)) * [2.0, 1.0]
    pts[:, 2] = 0.01 * rng.normal(size=300)
    assert pca_2d(pts).explained_variance_ratio.sum() > 0.999


def test_bad_shapes_raise(tmp_path):
    out = tmp_path / "bad.png"
    good = [np.zeros((5, 2)), np.ones((5, 2))]
    with pytest.raises(ValueError):
        pca_2d(np.zeros((10, 1)))
    with pytest.raises(ValueError):
        pca_2d(np.zeros(10))
    with pytest.raises(ValueError):
        pca_2d(np.zeros((10, 3)))(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="recons"):
        plot_reconstructions(out, good, good[:1], None, None, "t")
    with pytest.raises(ValueError):
        plot_reconstructions(out, good, [np.zeros((5, 3))] * 2, None, None, "t")
    with pytest.raises(ValueError):
        plot_reconstructions(out, good, good, np.array([0, 1, 2]), None, "t")
    with pytest.raises(ValueError):
        plot_reconstructions(out, good, good, np.array([0, 1]), ["only one"], "t")
    with pytest.raises(ValueError):
        plot_latent(out, np.zeros(5), None, None, "t")
    with pytest.raises(ValueError):
        plot_latent(out, np.zeros((5, 2)), np.zeros(4, dtype=int), None, "t")
    with pytest.raises(ValueError):
        plot_interpolation(out, good, [0.0], "t")
    with pytest.raises(ValueError):
        plot_interpolation(out, good, [0.0, 1.0], "t", z1=np.zeros(3), z2=np.zeros(4))
    with pytest.raises(ValueError):
        plot_generated(out, good, ["a"], "t")
    with pytest.raises(ValueError):
        plot_generated(out, [np.zeros((5, 2)), np.zeros((5, 3))], ["a", "b"], "t")
    with pytest.raises(ValueError):
        plot_generated(out, [], [], "t")
    assert not out.exists()
    assert os.listdir(tmp_path) == []


def test_figures_are_closed(tmp_path):
    import matplotlib.pyplot as plt

    before = len(plt.get_fignums())
    plot_generated(tmp_path / "a.png", [np.zeros((3, 2))], ["x"], "t")
    with pytest.raises(ValueError):
        plot_generated(tmp_path / "b.png", [np.zeros((3, 2))], ["x", "y"], "t")
    assert len(plt.get_fignums()) == before
    assert figures.matplotlib.get_backend().lower() == "agg"


@pytest.mark.parametrize("n, legend", [(3, True), (256, False)])
def test_generated_plot_stays_readable_for_many_codes(tmp_path, monkeypatch, n, legend):
    from learner.eval import figures
    seen = []
    real_save = figures._save
    monkeypatch.setattr(figures, "_save", lambda fig, path: (seen.append(fig), real_save(fig, path)))
    rng = np.random.default_rng(0)
    plot_generated(tmp_path / "g.png", [np.cumsum(rng.normal(size=(20, 2)), 0) for _ in range(n)],
                   [f"z={i}" for i in range(n)], "codes")
    fig = seen[0]
    main_ax = fig.axes[0]
    assert (main_ax.get_legend() is not None) == legend
    assert len(fig.axes) == (1 if legend else 2)          # a colorbar instead of a 256-entry legend
    assert (tmp_path / "g.png").stat().st_size > 1000
