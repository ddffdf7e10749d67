"""The motion manifold: a VAE from 63-dim poses to a low-dimensional latent space (the paper's
section 3.5), trained on every frame of the motion clips before imitation.

Clips are encoded (posterior means) into latent trajectories, cut into segments of at most
``motion_segment`` frames; those are the expert demonstrations of the ``motion`` task.

The valid region of the manifold - where the imitation environment lets a point go - is the
axis-aligned box spanned by the encoded training frames, widened on each side by
``motion_margin`` times its range. A generated point that leaves it would decode to a pose the
data never produced, so an episode ends after the first step that puts any coordinate on or past
an edge of the box (the kinematic environment's bounds, the same rule as for a user's own data).
"""

from __future__ import annotations

import hashlib
import io
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from common.atomic import atomic_write_bytes
from common.gaussian import clamp_logvar, gaussian_kl_standard, reparameterize
from common.pose import POSE_DIM

MANIFOLD_FILE = "manifold.pt"
_FORMAT = "mmgail-manifold-v1"
STD_FLOOR = 0.05   # radians


class ManifoldError(RuntimeError):
    """A manifold file that is missing, corrupt or belongs to other data/settings."""


class MotionVAE(nn.Module):
    """Pose VAE: standardized pose -> (mu, logvar) in R^k -> reconstructed standardized pose."""

    def __init__(self, *, latent: int, hidden: int, mean: np.ndarray, std: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        self.enc = nn.Sequential(nn.Linear(POSE_DIM, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 2 * latent))
        self.dec = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, POSE_DIM))
        self.latent = latent

    def encode(self, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, logvar = self.enc((poses - self.mean) / self.std).chunk(2, dim=-1)
        return mu, clamp_logvar(logvar)

    def decode(self, y: torch.Tensor) -> torch.Tensor:
        """Latent points -> poses (radians)."""
        return self.dec(y) * self.std + self.mean


def vae_loss(model: MotionVAE, poses: torch.Tensor, kl_weight: float, gen: torch.Generator
             ) -> tuple[torch.Tensor, dict[str, float]]:
    """Mean squared error of the standardized reconstruction (summed over the 63 dims, averaged
    over frames) + kl_weight * KL(q(y|x) || N(0, I)) averaged over frames."""
    mu, logvar = model.encode(poses)
    y = reparameterize(mu, logvar, torch.randn(mu.shape, generator=gen))
    rec = model.dec(y)
    target = (poses - model.mean) / model.std
    mse = (rec - target).pow(2).sum(-1).mean()
    kl = gaussian_kl_standard(mu, logvar).mean()
    return mse + kl_weight * kl, {"mse": float(mse.detach()), "kl": float(kl.detach())}


@dataclass(frozen=True)
class ManifoldSettings:
    latent: int
    hidden: int
    epochs: int
    batch: int
    lr: float
    kl_weight: float
    seed: int

    def key(self, data_digest: str) -> str:
        payload = json.dumps({**self.__dict__, "data": data_digest}, sort_keys=True)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


def frames_digest(frames: np.ndarray) -> str:
    h = hashlib.sha256()
    h.update(str(frames.shape).encode())
    h.update(np.ascontiguousarray(frames, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def train_manifold(frames: np.ndarray, s: ManifoldSettings, *, log=print) -> tuple[MotionVAE, dict]:
    """Train the pose VAE on (N, 63) frames; returns the model (eval mode) and training stats."""
    frames = np.asarray(frames, dtype=np.float64)
    torch.manual_seed(s.seed)
    gen = torch.Generator().manual_seed(s.seed + 1)
    std = frames.std(0)
    # a floor of 0.05 rad keeps nearly constant joints from being blown up to unit variance
    model = MotionVAE(latent=s.latent, hidden=s.hidden, mean=frames.mean(0), std=np.maximum(std, STD_FLOOR))
    opt = torch.optim.Adam(model.parameters(), lr=s.lr)
    X = torch.as_tensor(frames, dtype=torch.float32)
    n = len(X)
    t0 = time.perf_counter()
    hist = []
    for epoch in range(s.epochs):
        perm = torch.randperm(n, generator=gen)
        tot, cnt = {"mse": 0.0, "kl": 0.0}, 0
        for b in range(0, n, s.batch):
            loss, st = vae_loss(model, X[perm[b:b + s.batch]], s.kl_weight, gen)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            tot["mse"] += st["mse"]
            tot["kl"] += st["kl"]
            cnt += 1
        hist.append({k: v / cnt for k, v in tot.items()})
        if epoch == 0 or (epoch + 1) % 8 == 0 or epoch + 1 == s.epochs:
            log(f"manifold epoch {epoch + 1}/{s.epochs}: reconstruction {hist[-1]['mse']:.4f} "
                f"(standardized, per frame), KL {hist[-1]['kl']:.3f}  [{time.perf_counter() - t0:.0f} s]")
    model.eval()
    return model, {"epochs": s.epochs, "frames": n, "seconds": time.perf_counter() - t0, "final": hist[-1]}


@torch.no_grad()
def encode_means(model: MotionVAE, poses: np.ndarray) -> np.ndarray:
    mu, _ = model.encode(torch.as_tensor(np.array(poses, dtype=np.float32)))
    return mu.double().numpy()


@torch.no_grad()
def decode_points(model: MotionVAE, points: np.ndarray) -> np.ndarray:
    return model.decode(torch.as_tensor(np.asarray(points), dtype=torch.float32)).double().numpy()


@torch.no_grad()
def reconstruction_error(model: MotionVAE, poses: np.ndarray) -> dict[str, float]:
    """Encode to the mean and decode: RMS joint-angle error (radians) and the standardized MSE."""
    x = np.asarray(poses, dtype=np.float64)
    rec = decode_points(model, encode_means(model, x))
    std = model.std.double().numpy()
    return {"rms_rad": float(np.sqrt(np.mean((rec - x) ** 2))),
            "standardized_mse": float(np.mean(((rec - x) / std) ** 2))}


def save_manifold(path: Path, model: MotionVAE, key: str, info: dict) -> None:
    buf = io.BytesIO()
    torch.save({"format": _FORMAT, "key": key, "latent": model.latent, "hidden": model.enc[0].out_features,
                "state": model.state_dict(), "info": json.dumps(info)}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_manifold(path: Path, key: str) -> MotionVAE:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:   # noqa: BLE001 - truncated/garbage files raise many kinds
        raise ManifoldError(f"{path}: not a readable manifold file ({type(e).__name__}: {e})") from None
    if not isinstance(blob, dict) or blob.get("format") != _FORMAT:
        raise ManifoldError(f"{path}: not an mmgail manifold file")
    if blob.get("key") != key:
        raise ManifoldError(f"{path}: trained on other motion data or settings (key {blob.get('key')} != {key})")
    st = blob["state"]
    model = MotionVAE(latent=int(blob["latent"]), hidden=int(blob["hidden"]), mean=st["mean"].numpy(),
                      std=st["std"].numpy())
    model.load_state_dict(st)
    model.eval()
    return model


def segments(trajectory: np.ndarray, max_len: int) -> list[np.ndarray]:
    """Cut a (T, d) trajectory into consecutive pieces of at most ``max_len`` frames (a last piece
    shorter than 2 frames is dropped)."""
    out = [trajectory[i:i + max_len] for i in range(0, len(trajectory), max_len)]
    return [p for p in out if len(p) >= 2]
