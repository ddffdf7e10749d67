"""Motion clips: the procedural walk/run generator, AMASS ``.npz`` and BVH loaders, BVH writer.

A clip is a (T, 63) float64 array of poses (see :mod:`common.pose`) at a known frame rate.
:class:`MotionClips` holds a validated, labelled set of them.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.atomic import atomic_write_text
from common.pose import (END_SITES, JOINT_NAMES, NUM_JOINTS, OFFSETS, PARENTS, PELVIS_HEIGHT, POSE_DIM,
                         ROOT_NAME, as_poses, axis_angle_to_matrix, clip_to_limits, euler_to_matrix,
                         local_rotations, matrix_to_axis_angle, matrix_to_euler_zxy, resample_poses)

GAIT_MODES = ("walk", "run")


class MotionDataError(ValueError):
    """A motion file (AMASS .npz or BVH) or directory that cannot be used; names the file."""


@dataclass(frozen=True, eq=False)
class MotionClips:
    clips: tuple[np.ndarray, ...]
    """Clip i: (T_i, 63) poses, read-only."""
    modes: np.ndarray | None
    """(N,) int labels (evaluation only), or None."""
    mode_names: tuple[str, ...] | None
    fps: float
    source: str

    def __post_init__(self) -> None:
        if not self.clips:
            raise MotionDataError(f"{self.source}: no motion clips")
        out = []
        for i, c in enumerate(self.clips):
            arr = np.array(as_poses(c, what=f"{self.source}: clip {i}"))
            if len(arr) < 2:
                raise MotionDataError(f"{self.source}: clip {i} has {len(arr)} frames, needs at least 2")
            arr.setflags(write=False)
            out.append(arr)
        object.__setattr__(self, "clips", tuple(out))
        if not (self.fps > 0 and math.isfinite(self.fps)):
            raise MotionDataError(f"{self.source}: fps must be > 0, got {self.fps}")
        if self.modes is not None:
            m = np.asarray(self.modes, dtype=np.int64)
            if m.shape != (len(out),):
                raise MotionDataError(f"{self.source}: modes has shape {m.shape}, expected ({len(out)},)")
            m.setflags(write=False)
            object.__setattr__(self, "modes", m)

    @property
    def num_frames(self) -> int:
        return int(sum(len(c) for c in self.clips))

    def all_frames(self) -> np.ndarray:
        return np.concatenate(self.clips, axis=0)


# ---------------------------------------------------------------------------------------------
# procedural gaits
# ---------------------------------------------------------------------------------------------

# per-mode ranges: gait-cycle frequency (Hz), amplitude scale ("stride"), and the shape numbers
_GAIT = {
    "walk": dict(freq=(0.80, 1.05), hip_amp=0.38, hip_off=-0.08, knee_base=0.08, knee_amp=1.00,
                 ankle_amp=0.22, arm_amp=0.28, elbow=0.30, elbow_amp=0.10, lean=0.04, twist=0.08),
    "run": dict(freq=(1.30, 1.60), hip_amp=0.62, hip_off=-0.30, knee_base=0.35, knee_amp=1.55,
                ankle_amp=0.35, arm_amp=0.55, elbow=1.35, elbow_amp=0.25, lean=0.20, twist=0.14),
}
ARMS_DOWN = 1.25   # shoulder rotation (rad) that brings the T-pose arms down to the sides


def _rx(a):
    return _rot(a, 0)


def _rot(a, axis):
    aa = np.zeros(np.shape(a) + (3,))
    aa[..., axis] = a
    return aa


def gait_clip(mode: str, *, frames: int, fps: float, rng: np.random.Generator) -> np.ndarray:
    """One cyclic walking or running clip: (frames, 63) poses.

    Randomized per clip: gait-cycle frequency (the cadence), stride (amplitude scale, 0.85-1.15),
    starting phase, a small per-joint bias, and slowly varying noise (0.01 rad, smoothed over 0.3 s). Sign conventions
    (SMPL axes): hip flexion is a negative rotation about x (leg forward), knee flexion positive
    about x (shank back), elbow flexion about the upper arm's y axis (forearm forward).
    """
    if mode not in _GAIT:
        raise ValueError(f"gait mode {mode!r}; expected one of {', '.join(GAIT_MODES)}")
    g = _GAIT[mode]
    freq = rng.uniform(*g["freq"])
    stride = rng.uniform(0.85, 1.15)
    phase0 = rng.uniform(0.0, 2 * np.pi)
    t = np.arange(frames) / fps
    ph = 2 * np.pi * freq * t + phase0
    P = np.zeros((frames, NUM_JOINTS, 3))
    J = {n: i for i, n in enumerate(JOINT_NAMES)}
    for side, shift in (("L", 0.0), ("R", np.pi)):
        p = ph + shift
        P[:, J[f"{side}_Hip"], 0] = g["hip_off"] - stride * g["hip_amp"] * np.sin(p)
        # knee flexes once per cycle, peaking in the swing phase (after the hip's forward swing starts)
        swing = 0.5 * (1.0 - np.cos(p - 0.6))
        P[:, J[f"{side}_Knee"], 0] = g["knee_base"] + stride * g["knee_amp"] * swing ** 2
        P[:, J[f"{side}_Ankle"], 0] = stride * g["ankle_amp"] * np.sin(p + 0.9)
        # arm swings opposite to the same-side leg; T-pose arms brought down about z first
        down = -ARMS_DOWN if side == "L" else ARMS_DOWN
        swing_arm = stride * g["arm_amp"] * np.sin(p)
        R = axis_angle_to_matrix(_rx(swing_arm)) @ axis_angle_to_matrix(_rot(np.full(frames, down), 2))
        P[:, J[f"{side}_Shoulder"]] = matrix_to_axis_angle(R)
        flex = g["elbow"] + g["elbow_amp"] * np.sin(p + 0.5)
        P[:, J[f"{side}_Elbow"], 1] = -flex if side == "L" else flex
    P[:, J["Spine1"], 0] = g["lean"]
    P[:, J["Spine1"], 1] = g["twist"] * np.sin(ph)
    P[:, J["Spine3"], 1] = -0.5 * g["twist"] * np.sin(ph)
    P[:, J["Neck"], 0] = -0.5 * g["lean"]
    P += rng.normal(0.0, 0.03, size=(1, NUM_JOINTS, 3)) * (np.abs(P).max(axis=0, keepdims=True) > 0)
    # slowly varying noise (white noise smoothed over ~0.3 s), so clips stay smooth in time
    k = max(1, int(round(0.3 * fps)))
    white = rng.normal(0.0, 0.01 * math.sqrt(k), size=(frames + k - 1, NUM_JOINTS, 3))
    csum = np.cumsum(np.concatenate([np.zeros((1, NUM_JOINTS, 3)), white]), axis=0)
    P += (csum[k:] - csum[:-k]) / k
    return clip_to_limits(P.reshape(frames, POSE_DIM))


def generate_gaits(per_mode: int, *, frames: int = 128, fps: float = 30.0, seed: int = 0) -> MotionClips:
    """``per_mode`` walking and ``per_mode`` running clips, deterministic for ``seed``."""
    if per_mode < 1 or frames < 2:
        raise ValueError(f"per_mode must be >= 1 and frames >= 2, got {per_mode}, {frames}")
    rng = np.random.default_rng([seed, 4242])
    clips, modes = [], []
    for m, name in enumerate(GAIT_MODES):
        for _ in range(per_mode):
            clips.append(gait_clip(name, frames=frames, fps=fps, rng=rng))
            modes.append(m)
    return MotionClips(tuple(clips), np.array(modes), GAIT_MODES, float(fps),
                       f"procedural:per_mode={per_mode},frames={frames},fps={fps},seed={seed}")


# ---------------------------------------------------------------------------------------------
# AMASS
# ---------------------------------------------------------------------------------------------

def load_amass_file(path, *, fps: float) -> np.ndarray:
    """Body poses of one AMASS ``.npz`` (``poses[:, 3:66]``), resampled from its
    ``mocap_framerate`` (or ``mocap_frame_rate``) to ``fps``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            if "poses" not in keys:
                raise MotionDataError(f"{path}: no 'poses' array (keys: {', '.join(sorted(keys)) or 'none'})")
            poses = np.asarray(z["poses"])
            rate_key = "mocap_framerate" if "mocap_framerate" in keys else (
                "mocap_frame_rate" if "mocap_frame_rate" in keys else None)
            if rate_key is None:
                raise MotionDataError(f"{path}: no 'mocap_framerate' (or 'mocap_frame_rate') entry")
            rate = float(np.asarray(z[rate_key]).reshape(-1)[0])
    except MotionDataError:
        raise
    except Exception as e:   # noqa: BLE001 - numpy raises many kinds for broken files
        raise MotionDataError(f"{path}: not a readable .npz file ({type(e).__name__}: {e})") from None
    if poses.dtype.kind not in "fiu" or poses.ndim != 2 or poses.shape[1] < 66:
        raise MotionDataError(f"{path}: 'poses' must be numeric (T, >= 66), got {poses.dtype} {poses.shape}")
    if not (rate > 0 and math.isfinite(rate)):
        raise MotionDataError(f"{path}: {rate_key} = {rate}; must be > 0")
    body = poses[:, 3:66].astype(np.float64)
    if not np.all(np.isfinite(body)):
        frame = int(np.argwhere(~np.isfinite(body))[0, 0])
        raise MotionDataError(f"{path}: non-finite pose value in frame {frame}")
    if len(body) < 2:
        raise MotionDataError(f"{path}: {len(body)} frames; needs at least 2")
    return resample_poses(body, rate, fps)


# ---------------------------------------------------------------------------------------------
# BVH
# ---------------------------------------------------------------------------------------------

def _norm_name(name: str) -> str:
    name = name.split(":")[-1]                       # "mixamorig:LeftArm" -> "LeftArm"
    return re.sub(r"[^a-z0-9]", "", name.lower())


# names other skeletons use for our joints (normalized: lowercase, alphanumerics only)
_ALIASES: dict[str, tuple[str, ...]] = {
    "Pelvis": ("pelvis", "hips", "hip", "root"),
    "L_Hip": ("lhip", "leftupleg", "leftthigh", "lthigh", "leftupperleg", "lupleg"),
    "R_Hip": ("rhip", "rightupleg", "rightthigh", "rthigh", "rightupperleg", "rupleg"),
    "Spine1": ("spine1", "spine", "lowerback", "abdomen"),
    "L_Knee": ("lknee", "leftleg", "leftshin", "lshin", "leftlowerleg", "lleg"),
    "R_Knee": ("rknee", "rightleg", "rightshin", "rshin", "rightlowerleg", "rleg"),
    "Spine2": ("spine2", "spine1b", "chest"),
    "L_Ankle": ("lankle", "leftfoot", "lfoot"),
    "R_Ankle": ("rankle", "rightfoot", "rfoot"),
    "Spine3": ("spine3", "upperchest", "chest2", "spine2b"),
    "L_Foot": ("lfoot2", "lefttoebase", "lefttoe", "ltoes", "ltoe", "lefttoes"),
    "R_Foot": ("rfoot2", "righttoebase", "righttoe", "rtoes", "rtoe", "righttoes"),
    "Neck": ("neck", "neck1"),
    "L_Collar": ("lcollar", "leftshoulder", "lclavicle", "leftclavicle"),
    "R_Collar": ("rcollar", "rightshoulder", "rclavicle", "rightclavicle"),
    "Head": ("head",),
    "L_Shoulder": ("lshoulder", "leftarm", "leftupperarm", "luparm", "lhumerus"),
    "R_Shoulder": ("rshoulder", "rightarm", "rightupperarm", "ruparm", "rhumerus"),
    "L_Elbow": ("lelbow", "leftforearm", "leftlowerarm", "lforearm", "lradius"),
    "R_Elbow": ("relbow", "rightforearm", "rightlowerarm", "rforearm", "rradius"),
    "L_Wrist": ("lwrist", "lefthand", "lhand"),
    "R_Wrist": ("rwrist", "righthand", "rhand"),
}


@dataclass
class _BvhJoint:
    name: str
    parent: int
    offset: tuple[float, float, float]
    channels: list[str]
    first_channel: int


def _parse_bvh(text: str, path: Path) -> tuple[list[_BvhJoint], float, np.ndarray]:
    tokens = text.split()
    pos = 0

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise MotionDataError(f"{path}: unexpected end of file in the HIERARCHY section")
        pos += 1
        return tokens[pos - 1]

    if not tokens or tokens[0] != "HIERARCHY":
        raise MotionDataError(f"{path}: not a BVH file (does not start with HIERARCHY)")
    pos = 1
    joints: list[_BvhJoint] = []
    stack: list[int] = []
    nch = 0
    pending: int | None = None       # -2 marks an End Site block
    while True:
        tok = take()
        if tok in ("ROOT", "JOINT"):
            name = take()
            pending = len(joints)
            joints.append(_BvhJoint(name, stack[-1] if stack else -1, (0.0, 0.0, 0.0), [], nch))
        elif tok == "End":
            take()   # "Site"
            pending = -2
        elif tok == "{":
            stack.append(pending if pending is not None else -3)
            pending = None
        elif tok == "}":
            if not stack:
                raise MotionDataError(f"{path}: unbalanced '}}' in HIERARCHY")
            stack.pop()
            if not stack:
                break
        elif tok == "OFFSET":
            try:
                off = tuple(float(take()) for _ in range(3))
            except ValueError:
                raise MotionDataError(f"{path}: non-numeric OFFSET") from None
            if stack and stack[-1] >= 0:
                joints[stack[-1]].offset = off   # type: ignore[assignment]
        elif tok == "CHANNELS":
            try:
                n = int(take())
            except ValueError:
                raise MotionDataError(f"{path}: bad CHANNELS count") from None
            chans = [take() for _ in range(n)]
            if not stack or stack[-1] < 0:
                raise MotionDataError(f"{path}: CHANNELS outside a joint")
            j = joints[stack[-1]]
            j.channels, j.first_channel = chans, nch
            nch += n
        else:
            raise MotionDataError(f"{path}: unexpected token {tok!r} in HIERARCHY")
    try:
        if take() != "MOTION":
            raise MotionDataError(f"{path}: no MOTION section after the hierarchy")
        if take() != "Frames:":
            raise MotionDataError(f"{path}: expected 'Frames:' in MOTION")
        frames = int(take())
        if take() != "Frame" or take() != "Time:":
            raise MotionDataError(f"{path}: expected 'Frame Time:' in MOTION")
        frame_time = float(take())
    except ValueError:
        raise MotionDataError(f"{path}: bad Frames / Frame Time line") from None
    values = tokens[pos:]
    if frames < 1 or not (frame_time > 0):
        raise MotionDataError(f"{path}: Frames {frames} / Frame Time {frame_time} must be positive")
    if len(values) != frames * nch:
        raise MotionDataError(f"{path}: MOTION has {len(values)} numbers; {frames} frames x {nch} channels "
                              f"need {frames * nch}")
    try:
        data = np.array(values, dtype=np.float64).reshape(frames, nch)
    except ValueError:
        raise MotionDataError(f"{path}: non-numeric value in MOTION") from None
    if not np.all(np.isfinite(data)):
        raise MotionDataError(f"{path}: non-finite value in MOTION")
    return joints, 1.0 / frame_time, data


def load_bvh_file(path, *, fps: float) -> np.ndarray:
    """Poses from a BVH file: each of our 21 joints is matched by name (SMPL names and common
    mocap names such as LeftUpLeg/LeftLeg/LeftFoot/LeftArm/LeftForeArm, a 'prefix:' is ignored);
    its local rotation channels become the joint's axis-angle; resampled to ``fps``.

    Rotations are taken relative to the file's own rest pose; joints in the file that are not
    matched are ignored. A skeleton where one of the 21 joints cannot be found is refused,
    naming the missing joints."""
    path = Path(path)
    try:
        text = path.read_text(errors="strict")
    except (OSError, UnicodeDecodeError) as e:
        raise MotionDataError(f"{path}: cannot read ({type(e).__name__}: {e})") from None
    joints, src_fps, data = _parse_bvh(text, path)
    by_name: dict[str, int] = {}
    for i, j in enumerate(joints):
        by_name.setdefault(_norm_name(j.name), i)
    mapping: dict[str, int] = {}
    for ours in JOINT_NAMES:
        cands = (_norm_name(ours),) + _ALIASES[ours]
        hit = next((by_name[c] for c in cands if c in by_name), None)
        if hit is not None:
            mapping[ours] = hit
    missing = [n for n in JOINT_NAMES if n not in mapping]
    if missing:
        raise MotionDataError(f"{path}: cannot map the skeleton onto the 21-joint body layout; no joint for "
                              f"{', '.join(missing)} (file has: {', '.join(j.name for j in joints)})")
    T = data.shape[0]
    poses = np.zeros((T, NUM_JOINTS, 3))
    for k, ours in enumerate(JOINT_NAMES):
        j = joints[mapping[ours]]
        rot = [(c[0].upper(), j.first_channel + i) for i, c in enumerate(j.channels) if c.lower().endswith("rotation")]
        if not rot:
            continue
        order = "".join(a for a, _ in rot)
        if len(order) != 3:
            raise MotionDataError(f"{path}: joint {j.name} has {len(order)} rotation channels; 0 or 3 supported")
        ang = np.deg2rad(data[:, [c for _, c in rot]])
        poses[:, k] = matrix_to_axis_angle(euler_to_matrix(ang, order))
    return resample_poses(poses.reshape(T, POSE_DIM), src_fps, fps)


def write_bvh(path, poses: np.ndarray, *, fps: float, scale: float = 100.0) -> Path:
    """Write (T, 63) poses as a BVH file (atomically): root ``Pelvis`` with 6 channels, the 21
    body joints with ZXY rotation channels in degrees, this project's bone offsets times
    ``scale`` (default centimetres), End Sites on the feet, head and hands. The root stays in
    place at pelvis height (no global motion is modelled)."""
    poses = as_poses(poses)
    path = Path(path)
    children: dict[int, list[int]] = {}
    for j, par in enumerate(PARENTS):
        children.setdefault(par, []).append(j)
    lines = ["HIERARCHY", f"ROOT {ROOT_NAME}", "{", "\tOFFSET 0.000000 0.000000 0.000000",
             "\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation"]
    order: list[int] = []

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        order.append(j)
        off = OFFSETS[j] * scale
        lines.extend([f"{ind}JOINT {JOINT_NAMES[j]}", f"{ind}{{", f"{ind}\tOFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}",
                      f"{ind}\tCHANNELS 3 Zrotation Xrotation Yrotation"])
        for c in children.get(j, []):
            emit(c, depth + 1)
        if j in END_SITES:
            e = np.asarray(END_SITES[j]) * scale
            lines.extend([f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}",
                          f"{ind}\t}}"])
        lines.append(f"{ind}}}")

    for c in children[-1]:
        emit(c, 1)
    lines.append("}")
    T = len(poses)
    eul = np.rad2deg(matrix_to_euler_zxy(local_rotations(poses)))          # (T, 21, 3)
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {1.0 / fps:.8f}"]
    root = np.array([0.0, PELVIS_HEIGHT * scale, 0.0, 0.0, 0.0, 0.0])
    for t in range(T):
        row = np.concatenate([root, eul[t, order].reshape(-1)])
        lines.append(" ".join(f"{v:.6f}" for v in row))
    text = "\n".join(lines) + "\n"
    atomic_write_text(path, text)
    return path


# ---------------------------------------------------------------------------------------------
# sources
# ---------------------------------------------------------------------------------------------

def load_motion_source(source: str, *, fps: float, per_mode: int, frames: int, seed: int) -> MotionClips:
    """``"procedural"`` -> :func:`generate_gaits`; a ``.npz``/``.bvh`` file or a directory of them ->
    loaded clips (no mode labels). Errors name the bad file."""
    if source == "procedural":
        return generate_gaits(per_mode, frames=frames, fps=fps, seed=seed)
    p = Path(source)
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.suffix.lower() in (".npz", ".bvh") and f.is_file())
        if not files:
            raise MotionDataError(f"{p}: directory holds no .npz or .bvh files")
    elif p.is_file():
        files = [p]
    else:
        raise MotionDataError(f"motion_source {source!r}: not 'procedural', a file or a directory")
    clips = []
    for f in files:
        if f.suffix.lower() == ".npz":
            clips.append(load_amass_file(f, fps=fps))
        elif f.suffix.lower() == ".bvh":
            clips.append(load_bvh_file(f, fps=fps))
        else:
            raise MotionDataError(f"{f}: expected a .npz (AMASS) or .bvh file")
    return MotionClips(tuple(clips), None, None, float(fps), str(p))
