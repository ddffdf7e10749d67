"""The layout of highway-styles' flat observation, and the features of the car ahead that
``leader_features`` appends to it (numpy only: no highway-env import, so that the learner's
statistics and the actors' environment share one definition).

The Kinematics observation, flattened in C order, is 5 rows of (x, y, vx, vy): the ego's row
first and absolute, the 4 nearest vehicles ahead relative to the ego, each mapped to [-1, 1]
(x by +-200 m, y by +-12 m, speeds by +-80 m/s) and clipped; a missing vehicle's row is zeros.

**The car ahead** (:func:`leader`) is the nearest observed vehicle with dx > 0 and |dy| < half a
lane: the one whose gap the style statistics' time headway measures. :func:`leader_features`
turns it into three columns, each of order one like the rest of the observation:

- the gap, dx / 200 m (1 when no vehicle is ahead in the lane);
- the closing speed, (ego vx - its vx) / 10 m/s (0 when none);
- the time headway, gap / ego vx / 10 s, clipped to [0, 1] (1 when none, or the ego below 1 m/s).

A policy and a discriminator that read the observation alone have to find the car ahead among
four unordered rows by a comparison of |dy| with half a lane and a minimum over dx; with these
columns the car following that the styles differ by is one input away.

**The lanes beside** (:func:`lane_features`, with ``lane_features``): for the lane on each side
of the ego's (``left`` = y - 4 m, ``right`` = y + 4 m; the ego's lane is its y rounded to a lane
centre), three more columns each:

- whether the lane exists (1) or the ego is on the road's edge there (0);
- the gap to the nearest observed vehicle in that lane, dx / 200 m: 1 when none is seen, 0 when
  the lane does not exist, and down to -0.05 for a car alongside or just behind (the observation
  holds vehicles down to two car lengths behind);
- that vehicle's closing speed, (ego vx - its vx) / 10 m/s (0 when none, or no lane).

An overtake is the expert's choice of a gap in the lane beside; without these columns a policy
has to find that lane's cars among the unordered rows, as it had to find the car ahead.
"""

from __future__ import annotations

import numpy as np

OBSERVED = 5
FEATURES = ("x", "y", "vx", "vy")
KINEMATICS_DIM = OBSERVED * len(FEATURES)
X_RANGE, Y_RANGE, V_RANGE = 200.0, 12.0, 80.0
"""Half-widths of the observation's normalisation (highway-env's: 5 and 2 maximum speeds of 40 m/s,
and the lanes' total width of 4 m each, 3 lanes)."""
LANE_WIDTH = 4.0
MIN_SPEED = 1.0
"""m/s: below it the time headway is not defined."""
LEADER_NAMES = ("leader_gap", "leader_closing", "leader_headway")
GAP_SCALE, CLOSING_SCALE, HEADWAY_SCALE = X_RANGE, 10.0, 10.0
"""What the three leader features are divided by: m, m/s, s."""
LANES = 3
"""The road's lanes, centred at y = 0, 4, 8 m."""
LANE_NAMES = tuple(f"{side}_{what}" for side in ("left", "right") for what in ("lane", "gap", "closing"))
LEADER_DIM = KINEMATICS_DIM + len(LEADER_NAMES)
LANES_DIM = LEADER_DIM + len(LANE_NAMES)


def leader(flat_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For observations (..., >= 20) in the layout above: (gap m, the car ahead's relative vx m/s,
    the ego's vx m/s), each (...); gap is inf and relative vx 0 where no vehicle is ahead in the
    ego's lane. Extra columns after the first 20 are ignored."""
    o = np.asarray(flat_obs, dtype=np.float64)
    if o.shape[-1] < KINEMATICS_DIM:
        raise ValueError(f"highway observations need {KINEMATICS_DIM} columns, got shape {o.shape}")
    o = o[..., :KINEMATICS_DIM].reshape(o.shape[:-1] + (OBSERVED, len(FEATURES)))
    others = o[..., 1:, :]
    dx, dy = others[..., 0] * X_RANGE, others[..., 1] * Y_RANGE
    present = np.any(others != 0.0, axis=-1)
    ahead = present & (dx > 0) & (np.abs(dy) < LANE_WIDTH / 2)
    masked = np.where(ahead, dx, np.inf)
    k = np.argmin(masked, axis=-1)
    gap = np.take_along_axis(masked, k[..., None], axis=-1)[..., 0]
    rel_vx = np.take_along_axis(others[..., 2] * V_RANGE, k[..., None], axis=-1)[..., 0]
    rel_vx = np.where(np.isfinite(gap), rel_vx, 0.0)
    return gap, rel_vx, o[..., 0, 2] * V_RANGE


def leader_features(flat_obs: np.ndarray) -> np.ndarray:
    """(..., 3) float32: the leader features of observations (..., >= 20) (module docstring)."""
    gap, rel_vx, ego_vx = leader(flat_obs)
    seen = np.isfinite(gap)
    with np.errstate(divide="ignore", invalid="ignore"):
        headway = np.where(seen & (ego_vx > MIN_SPEED), gap / np.maximum(ego_vx, MIN_SPEED), np.inf)
    out = np.stack([np.where(seen, gap / GAP_SCALE, 1.0), np.where(seen, -rel_vx / CLOSING_SCALE, 0.0),
                    np.clip(headway / HEADWAY_SCALE, 0.0, 1.0)], axis=-1)
    return out.astype(np.float32)


def with_leader_features(flat_obs: np.ndarray) -> np.ndarray:
    """Observations (..., 20) with the leader features appended: (..., 23), float32."""
    o = np.asarray(flat_obs, dtype=np.float32)
    if o.shape[-1] != KINEMATICS_DIM:
        raise ValueError(f"expected highway observations of {KINEMATICS_DIM} columns, got shape {o.shape}")
    return np.concatenate([o, leader_features(o)], axis=-1)


def lane_features(flat_obs: np.ndarray) -> np.ndarray:
    """(..., 6) float32: the features of the lanes beside the ego's (module docstring), for
    observations (..., >= 20) in the layout above; extra columns after the first 20 are ignored."""
    o = np.asarray(flat_obs, dtype=np.float64)
    if o.shape[-1] < KINEMATICS_DIM:
        raise ValueError(f"highway observations need {KINEMATICS_DIM} columns, got shape {o.shape}")
    o = o[..., :KINEMATICS_DIM].reshape(o.shape[:-1] + (OBSERVED, len(FEATURES)))
    lane = np.clip(np.rint(o[..., 0, 1] * Y_RANGE / LANE_WIDTH), 0, LANES - 1)
    others = o[..., 1:, :]
    dx, dy, rel_vx = others[..., 0] * X_RANGE, others[..., 1] * Y_RANGE, others[..., 2] * V_RANGE
    present = np.any(others != 0.0, axis=-1)
    cols = []
    for side in (-1.0, 1.0):
        exists = (lane + side >= 0) & (lane + side <= LANES - 1)
        there = present & (np.abs(dy - side * LANE_WIDTH) < LANE_WIDTH / 2)
        masked = np.where(there, dx, np.inf)
        k = np.argmin(masked, axis=-1)
        gap = np.take_along_axis(masked, k[..., None], axis=-1)[..., 0]
        seen = np.isfinite(gap)
        closing = np.where(seen, -np.take_along_axis(rel_vx, k[..., None], axis=-1)[..., 0] / CLOSING_SCALE, 0.0)
        cols += [exists.astype(np.float64), np.where(exists, np.where(seen, gap / GAP_SCALE, 1.0), 0.0),
                 np.where(exists, closing, 0.0)]
    return np.stack(cols, axis=-1).astype(np.float32)


def with_lane_features(flat_obs: np.ndarray) -> np.ndarray:
    """Observations (..., 20) with the leader and then the lane features appended: (..., 29), float32."""
    o = with_leader_features(flat_obs)
    return np.concatenate([o, lane_features(o)], axis=-1)
