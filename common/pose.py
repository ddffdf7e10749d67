"""Poses: the 21-joint body skeleton (SMPL body joint order), rotations, forward kinematics and
joint limits.

A pose is 63 floats: 21 body joints x 3 axis-angle components (radians), joint order as SMPL's
joints 1..21 (the pelvis, SMPL joint 0, is the root and is not part of a pose; the character's
global orientation and translation are not modelled). Coordinates are SMPL's: y up, z forward
(the way the character faces), x to the character's left. Lengths are metres.

Everything here is numpy; nothing imports torch.
"""

from __future__ import annotations

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle", "Spine3",
    "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head", "L_Shoulder", "R_Shoulder",
    "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist",
)
"""The 21 body joints of a pose, in order (SMPL joints 1..21)."""
NUM_JOINTS = len(JOINT_NAMES)
POSE_DIM = 3 * NUM_JOINTS
ROOT_NAME = "Pelvis"

# parent of each body joint in JOINT_NAMES order; -1 is the pelvis (root)
PARENTS: tuple[int, ...] = (-1, -1, -1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 8, 8, 11, 12, 13, 15, 16, 17, 18)

# offset of each joint from its parent in the rest pose (a T-pose, arms along +-x), metres.
# Approximate adult proportions chosen for this project (not fitted to any body model).
OFFSETS = np.array([
    [0.070, -0.090, 0.000],    # L_Hip from pelvis
    [-0.070, -0.090, 0.000],   # R_Hip
    [0.000, 0.110, -0.020],    # Spine1
    [0.030, -0.380, 0.000],    # L_Knee
    [-0.030, -0.380, 0.000],   # R_Knee
    [0.000, 0.130, 0.000],     # Spine2
    [-0.010, -0.400, -0.040],  # L_Ankle
    [0.010, -0.400, -0.040],   # R_Ankle
    [0.000, 0.050, 0.020],     # Spine3
    [0.040, -0.060, 0.120],    # L_Foot
    [-0.040, -0.060, 0.120],   # R_Foot
    [0.000, 0.210, -0.030],    # Neck
    [0.080, 0.120, -0.020],    # L_Collar
    [-0.080, 0.120, -0.020],   # R_Collar
    [0.000, 0.090, 0.050],     # Head
    [0.110, 0.040, -0.010],    # L_Shoulder
    [-0.110, 0.040, -0.010],   # R_Shoulder
    [0.260, -0.010, -0.020],   # L_Elbow
    [-0.260, -0.010, -0.020],  # R_Elbow
    [0.250, 0.010, 0.000],     # L_Wrist
    [-0.250, 0.010, 0.000],    # R_Wrist
], dtype=np.float64)
OFFSETS.setflags(write=False)

# end sites of the leaf joints (BVH "End Site" and the tip of each drawn limb)
END_SITES: dict[int, tuple[float, float, float]] = {
    9: (0.0, -0.02, 0.06), 10: (0.0, -0.02, 0.06),     # toes
    14: (0.0, 0.12, 0.0),                              # top of the head
    19: (0.08, 0.0, 0.0), 20: (-0.08, 0.0, 0.0),       # hands
}
PELVIS_HEIGHT = 0.93   # metres above the ground in the rest pose (feet on the floor)

# Per-joint limits on the axis-angle components (radians): generous ranges of human motion,
# used to keep generated clips plausible (the generator clips to them; tests check them).
_LIM = {
    "hip": ((-2.2, 0.9), (-0.8, 0.8), (-0.9, 0.9)),
    "knee": ((-0.1, 2.6), (-0.4, 0.4), (-0.4, 0.4)),
    "ankle": ((-0.9, 0.9), (-0.5, 0.5), (-0.5, 0.5)),
    "foot": ((-0.6, 0.6), (-0.3, 0.3), (-0.3, 0.3)),
    "spine": ((-0.6, 0.6), (-0.5, 0.5), (-0.4, 0.4)),
    "neck": ((-0.7, 0.7), (-0.8, 0.8), (-0.5, 0.5)),
    "collar": ((-0.4, 0.4), (-0.4, 0.4), (-0.4, 0.4)),
    "shoulder": ((-1.6, 1.6), (-1.6, 1.6), (-1.8, 1.8)),
    "elbow": ((-0.3, 0.3), (-2.6, 2.6), (-0.3, 0.3)),
    "wrist": ((-0.8, 0.8), (-0.8, 0.8), (-0.8, 0.8)),
}
_KIND = ("hip", "hip", "spine", "knee", "knee", "spine", "ankle", "ankle", "spine", "foot", "foot",
         "neck", "collar", "collar", "neck", "shoulder", "shoulder", "elbow", "elbow", "wrist", "wrist")
JOINT_LIMITS = np.array([_LIM[k] for k in _KIND], dtype=np.float64)   # (21, 3, 2): low, high
JOINT_LIMITS.setflags(write=False)


# ---------------------------------------------------------------------------------------------
# rotations
# ---------------------------------------------------------------------------------------------

def axis_angle_to_matrix(aa: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: (..., 3) axis-angle -> (..., 3, 3) rotation matrices."""
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = theta < 1e-12
    axis = aa / np.where(small, 1.0, theta)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    K = np.zeros(aa.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -z, y
    K[..., 1, 0], K[..., 1, 2] = z, -x
    K[..., 2, 0], K[..., 2, 1] = -y, x
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    R = eye + s * K + (1.0 - c) * (K @ K)
    return np.where(small[..., None], eye, R)


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 3) axis-angle with angle in [0, pi]."""
    R = np.asarray(R, dtype=np.float64)
    q = matrix_to_quaternion(R)
    return quaternion_to_axis_angle(q)


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0 (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = np.stack([
        np.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
        np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
        np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], axis=-2)                                                   # (..., 4, 4): each row ∝ q
    pick = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = np.take_along_axis(cands, pick[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    small = s < 1e-12
    return np.where(small, 2.0 * v, v / np.where(small, 1.0, s) * angle)


def axis_angle_to_quaternion(aa: np.ndarray) -> np.ndarray:
    aa = np.asarray(aa, dtype=np.float64)
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    small = theta < 1e-12
    axis = aa / np.where(small, 1.0, theta)
    return np.concatenate([np.cos(theta / 2), np.where(small, aa / 2, axis * np.sin(theta / 2))], -1)


def _axis_rot(axis: str, angle: np.ndarray) -> np.ndarray:
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(angle), np.zeros_like(angle)
    if axis == "X":
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    elif axis == "Z":
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    else:
        raise ValueError(f"rotation axis must be X, Y or Z, got {axis!r}")
    return np.stack([np.stack(r, -1) for r in rows], -2)


def euler_to_matrix(angles_rad: np.ndarray, order: str) -> np.ndarray:
    """(..., 3) angles applied in ``order`` as BVH channels do: R = R_order[0] R_order[1] R_order[2]."""
    angles_rad = np.asarray(angles_rad, dtype=np.float64)
    R = _axis_rot(order[0], angles_rad[..., 0])
    for k in (1, 2):
        R = R @ _axis_rot(order[k], angles_rad[..., k])
    return R


def matrix_to_euler_zxy(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) angles (z, x, y) with R = Rz(z) Rx(x) Ry(y)."""
    R = np.asarray(R, dtype=np.float64)
    x = np.arcsin(np.clip(R[..., 2, 1], -1.0, 1.0))
    z = np.arctan2(-R[..., 0, 1], R[..., 1, 1])
    y = np.arctan2(-R[..., 2, 0], R[..., 2, 2])
    return np.stack([z, x, y], -1)


# ---------------------------------------------------------------------------------------------
# poses
# ---------------------------------------------------------------------------------------------

def as_poses(poses, *, what: str = "poses") -> np.ndarray:
    """Validate and return (T, 63) float64 poses."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != POSE_DIM:
        raise ValueError(f"{what}: expected shape (T, {POSE_DIM}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise ValueError(f"{what}: non-finite value in frame {bad}")
    return arr


def local_rotations(poses: np.ndarray) -> np.ndarray:
    """(T, 63) -> (T, 21, 3, 3)."""
    p = np.asarray(poses, dtype=np.float64)
    return axis_angle_to_matrix(p.reshape(p.shape[0], NUM_JOINTS, 3))


def forward_kinematics(poses: np.ndarray, *, root_height: float = PELVIS_HEIGHT,
                       with_end_sites: bool = False) -> np.ndarray:
    """Joint positions of (T, 63) poses: (T, 22, 3), index 0 the pelvis, then JOINT_NAMES order.

    With ``with_end_sites`` the end sites of the leaf joints follow (in END_SITES order).
    """
    p = np.asarray(poses, dtype=np.float64)
    T = p.shape[0]
    R = local_rotations(p)
    glob = np.empty((T, NUM_JOINTS, 3, 3))
    pos = np.empty((T, NUM_JOINTS + 1, 3))
    pos[:, 0] = (0.0, root_height, 0.0)
    for j in range(NUM_JOINTS):
        par = PARENTS[j]
        if par < 0:
            glob[:, j] = R[:, j]
            pos[:, j + 1] = pos[:, 0] + OFFSETS[j]
        else:
            glob[:, j] = glob[:, par] @ R[:, j]
            pos[:, j + 1] = pos[:, par + 1] + glob[:, par] @ OFFSETS[j]
    if not with_end_sites:
        return pos
    ends = [pos[:, j + 1] + glob[:, j] @ np.asarray(off) for j, off in END_SITES.items()]
    return np.concatenate([pos, np.stack(ends, 1)], axis=1)


BONES: tuple[tuple[int, int], ...] = tuple((PARENTS[j] + 1, j + 1) for j in range(NUM_JOINTS))
"""(parent, child) index pairs into forward_kinematics' joint axis (0 = pelvis)."""


def clip_to_limits(poses: np.ndarray) -> np.ndarray:
    p = np.asarray(poses, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    return np.clip(p, JOINT_LIMITS[..., 0], JOINT_LIMITS[..., 1]).reshape(-1, POSE_DIM)


def within_limits(poses: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(T,) bool: every component of the frame inside JOINT_LIMITS."""
    p = np.asarray(poses, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    return np.all((p >= JOINT_LIMITS[..., 0] - tol) & (p <= JOINT_LIMITS[..., 1] + tol), axis=(1, 2))


def resample_poses(poses: np.ndarray, src_fps: float, dst_fps: float) -> np.ndarray:
    """Resample (T, 63) poses from ``src_fps`` to ``dst_fps``: per joint, normalized linear
    interpolation of unit quaternions (sign-aligned to the shortest path)."""
    p = np.asarray(poses, dtype=np.float64)
    if not (src_fps > 0 and dst_fps > 0):
        raise ValueError(f"frame rates must be > 0, got {src_fps} -> {dst_fps}")
    T = p.shape[0]
    if T < 2 or abs(src_fps - dst_fps) <= 1e-6 * dst_fps:
        return p.copy()
    duration = (T - 1) / src_fps
    n = int(np.floor(duration * dst_fps + 1e-6)) + 1
    t = np.minimum(np.arange(n) / dst_fps * src_fps, T - 1.0)                     # fractional source frame index
    i0 = np.minimum(np.floor(t).astype(np.int64), T - 2)
    w = (t - i0)[:, None, None]
    q = axis_angle_to_quaternion(p.reshape(T, NUM_JOINTS, 3))
    q0, q1 = q[i0], q[i0 + 1]
    q1 = np.where(np.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)
    qi = (1 - w) * q0 + w * q1
    qi /= np.linalg.norm(qi, axis=-1, keepdims=True)
    return quaternion_to_axis_angle(qi).reshape(n, POSE_DIM)


def hip_flexion(poses: np.ndarray) -> np.ndarray:
    """(T,) flexion angle of the left hip (rotation about its x axis, radians; negative = leg
    forward), from the joint's rotation matrix."""
    R = local_rotations(poses)[:, JOINT_NAMES.index("L_Hip")]
    return np.arctan2(R[:, 2, 1], R[:, 1, 1])


def dominant_frequency(signal: np.ndarray, fps: float, *, fmin: float = 0.3, fmax: float = 5.0) -> float:
    """Frequency (Hz) of the largest spectral peak of ``signal`` between fmin and fmax, refined by
    parabolic interpolation of the log power over a 16x zero-padded FFT with a Hann window."""
    x = np.asarray(signal, dtype=np.float64)
    x = x - x.mean()
    n = len(x)
    if n < 8:
        raise ValueError(f"need at least 8 samples for a frequency, got {n}")
    nfft = 16 * int(2 ** np.ceil(np.log2(n)))
    spec = np.abs(np.fft.rfft(x * np.hanning(n), nfft)) ** 2
    freqs = np.fft.rfftfreq(nfft, 1.0 / fps)
    band = np.flatnonzero((freqs >= fmin) & (freqs <= fmax))
    if band.size == 0:
        raise ValueError(f"no FFT bin between {fmin} and {fmax} Hz at {fps} fps")
    k = band[np.argmax(spec[band])]
    if 0 < k < len(spec) - 1:
        a, b, c = np.log(spec[k - 1: k + 2] + 1e-300)
        den = a - 2 * b + c
        shift = 0.5 * (a - c) / den if den != 0 else 0.0
        return float(freqs[k] + shift * (freqs[1] - freqs[0]))
    return float(freqs[k])
