"""The one typed training configuration of mmgail.

Defaults are taken from the paper's appendix A: the PPO hyperparameters of its Table A.3, the
loss weights beta=0.005, lambda_H=0.001, lambda_1=1.0 and lambda_2=0.5, and a latent dimension of 2.

The keys stay flat (one name, one value; TOML tables only group them), but each belongs to one
area of :data:`AREAS`, which ``mmgail train --help`` and the README use to list them in groups.

A config is frozen: it is built once (defaults, then a TOML file, then ``--set key=value``
overrides), validated as a whole, and never changed while a run goes on. Unknown keys and bad
values raise :class:`ConfigError` naming the key and what is allowed, before anything starts.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

from common.models import DEFAULT_MODEL, MODEL_NAMES, describe_models, model_spec
from common.tasks import REGISTRY as TASKS
from common.tasks import DEFAULT_TASK, DEMOS_TASK, describe_tasks, task_defaults, task_entry, task_options

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


UNTIL_METRICS = {"precision": (">=", 0.0, 1.0), "min_mode_share": (">=", 0.0, 1.0), "silhouette": (">=", -1.0, 1.0),
                 "s_mse": ("<=", 0.0, math.inf), "r_mse": ("<=", 0.0, math.inf)}
"""The bars ``until`` may set: the direction each is met in, and the range a bar may lie in
(an MSE bar must be above 0)."""


def parse_columns(text: str, key: str = "encoder_hide") -> tuple[int, ...]:
    """``"0, 1"`` -> ``(0, 1)`` (sorted); ``""`` -> ``()``; ConfigError naming a part that is not a
    column index or is given twice."""
    if not text.strip():
        return ()
    cols = []
    for part in (p.strip() for p in text.split(",")):
        if not part.isdigit():
            raise ConfigError(f"{key}: {part!r} is not an observation column index (comma-separated "
                              "integers from 0, e.g. '0,1')")
        cols.append(int(part))
    if len(set(cols)) != len(cols):
        raise ConfigError(f"{key}: {text!r} names a column twice")
    return tuple(sorted(cols))


def parse_until(text: str) -> tuple[tuple[str, str, float], ...]:
    """``"precision=0.9,s_mse=1e-4"`` -> ``(("precision", ">=", 0.9), ("s_mse", "<=", 1e-4))``;
    ConfigError naming the part that is wrong."""
    bars = []
    for part in (p.strip() for p in text.split(",")):
        name, eq, value = part.partition("=")
        name = name.strip()
        if not eq or name not in UNTIL_METRICS:
            raise ConfigError(f"until: {part!r} is not METRIC=VALUE with METRIC one of {', '.join(UNTIL_METRICS)}")
        op, lo, hi = UNTIL_METRICS[name]
        try:
            v = float(value)
        except ValueError:
            raise ConfigError(f"until: {part!r}: {value.strip()!r} is not a number") from None
        if not math.isfinite(v) or v < lo or v > hi or (op == "<=" and v <= 0):
            raise ConfigError(f"until: {name}={value.strip()} can never be met: it must lie in "
                              f"{'(0, inf)' if op == '<=' else f'[{lo:g}, {hi:g}]'}")
        bars.append((name, op, v))
    return tuple(bars)


class ConfigError(ValueError):
    """A configuration key or value a user gave is not acceptable."""


AREAS: tuple[str, ...] = ("data", "pose", "model", "algorithm", "runtime", "evaluation")
"""The areas config keys are grouped by in ``--help``, in the order they are listed."""

AREA_TITLES: dict[str, str] = {
    "data": "task, expert demonstrations and the held-out set",
    "pose": "pose data and the pose VAE manifold of the motion task (env = 'motion')",
    "model": "which model is trained, and the keys only some models read",
    "algorithm": "seed, run length, rollout sizes, networks, PPO, cVAE/contrastive terms, discriminator",
    "runtime": "how a run is executed: Ray or inline, streaming, metrics, actors, checkpoints, logging",
    "evaluation": "held-out evaluation, during training and by mmgail eval",
}


def _f(default: Any, doc: str, *, area: str, lo: float | None = None, hi: float | None = None,
       choices: tuple[str, ...] | None = None, lo_open: bool = False) -> Any:
    if area not in AREAS:
        raise ValueError(f"config area {area!r} is not one of {', '.join(AREAS)}")
    meta = {"doc": doc, "area": area, "lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open}
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class TrainConfig:
    # --- data and environment -------------------------------------------------------------
    env: str = _f(DEFAULT_TASK, "Task: " + describe_tasks() + ".", area="data")
    demos_per_mode: int = _f(1024, "Expert demonstrations generated per mode (built-in tasks).", lo=1, hi=1000000, area="data")
    demo_seed: int = _f(0, "Seed of the generated training expert set (built-in tasks).", lo=0, area="data")
    heldout_seed: int = _f(1_000_003, "Seed of the generated held-out expert set used only by evaluation.",
                           lo=0, area="data")
    heldout_fraction: float = _f(
        0.1, "Share of a user's .npz trajectories kept out of training for evaluation.", lo=0.0, hi=0.5, area="data")
    max_steps: int = _f(0, "Episode length cap: for a user's .npz the longest demonstration when 0; for a Gymnasium "
                        "task its time limit (0 = the dataset's or the environment's own).", lo=0, hi=1000000, area="data")
    demos: str = _f("", "Demonstrations of a Gymnasium task: a local Minari dataset id (under MINARI_DATASETS_PATH), a "
                    "Minari dataset directory, or an .npz with observations, actions and lengths or offsets; '' = the "
                    "task's own scripted expert (maze3).", area="data")
    env_module: str = _f("", "A module to import before making a Gymnasium environment, in the learner and in every "
                         "actor: the one that registers your own environment's id (e.g. 'my_package.envs'); '' = "
                         "the known packages (gymnasium_robotics, highway_env) by the id's prefix.", area="data")
    env_kwargs: str = _f("", "Keyword arguments of a Gymnasium environment, as a JSON object (e.g. "
                         "'{\"continuing_task\": false}'); '' = none, or the ones the Minari dataset records.", area="data")
    leader_features: bool = _f(False, "highway-styles: append three columns to every observation, the gap to the car "
                               "ahead in the ego's lane, the closing speed and the time headway "
                               "(common/highway_obs.py), for the policy, the discriminator and the encoder alike; "
                               "other tasks reject it.", area="data")
    lane_features: bool = _f(False, "highway-styles with leader_features: append six more columns (23-28), for the "
                             "lane on each side of the ego's whether it exists, the gap to the nearest car seen in it "
                             "and that car's closing speed (common/highway_obs.py), for the policy and the "
                             "discriminator; the task's encoder_hide keeps them from the encoder (they tell the "
                             "lane). Without them set encoder_hide=0,1,5,9,13,17. Other tasks reject it.", area="data")
    # --- pose data of the motion task ---------------------------------------------------------
    motion_source: str = _f("procedural", "Pose data of the motion task: 'procedural' (built-in walk/run "
                            "generator), an AMASS .npz or BVH file, or a directory of them.", area="pose")
    motion_clips_per_mode: int = _f(300, "Procedural clips generated per gait (walk, run); the paper used 3,974 "
                                    "real clips per mode.", lo=1, hi=1000000, area="pose")
    motion_clip_frames: int = _f(128, "Frames of each procedural clip.", lo=8, hi=1000000, area="pose")
    motion_fps: float = _f(30.0, "Frame rate the motion data is resampled to (and BVH output uses).",
                           lo=1.0, hi=1000.0, area="pose")
    motion_segment: int = _f(256, "Longest expert trajectory (frames); longer clips are cut into segments.",
                             lo=8, hi=1000000, area="pose")
    motion_manifold: bool = _f(True, "Imitate on the learned motion manifold; false = directly on the 63-dim "
                               "poses (the paper's 'w/o manifold' ablation).", area="pose")
    motion_margin: float = _f(0.1, "Valid region of the manifold: the box of the encoded training frames widened "
                              "by this share of its range on each side; leaving it ends an episode.",
                              lo=0.0, hi=10.0, lo_open=True, area="pose")
    manifold_dim: int = _f(8, "Dimension of the motion manifold (the pose VAE's latent space).",
                           lo=1, hi=62, area="pose")
    manifold_hidden: int = _f(256, "Hidden units of the pose VAE's 2-layer encoder and decoder.",
                              lo=8, hi=4096, area="pose")
    manifold_epochs: int = _f(32, "Training epochs of the pose VAE over all frames.", lo=1, area="pose")
    manifold_batch: int = _f(256, "Minibatch of the pose VAE.", lo=1, area="pose")
    manifold_lr: float = _f(1e-3, "Adam learning rate of the pose VAE.", lo=0.0, lo_open=True, area="pose")
    manifold_kl: float = _f(0.01, "Weight of the pose VAE's KL term (reconstruction is the standardized squared "
                            "error summed over the 63 dims).", lo=0.0, area="pose")
    # --- model --------------------------------------------------------------------------
    model: str = _f(DEFAULT_MODEL, "Model: " + describe_models() + ".", choices=MODEL_NAMES, area="model")
    info_coef: float = _f(0.1, "infogail: weight of log q(z | window) added to the discriminator reward.",
                          lo=0, area="model")
    bc_iterations: int = _f(100_000, "bc: gradient steps (the paper's 100,000).", lo=1, area="model")
    cvae_bc_iterations: int = _f(100_000, "cvae-bc: gradient steps (the paper's 100,000; each reads whole "
                                 "trajectories through the GRU, far slower per step than bc on a CPU).",
                                 lo=1, area="model")
    bc_batch: int = _f(256, "bc: expert (s, a) pairs per gradient step (the paper's 256).", lo=1, hi=1000000, area="model")
    cvae_bc_trajectories: int = _f(16, "cvae-bc: whole expert trajectories per gradient step (the GRU reads each "
                                   "one end to end; on a CPU its cost grows with their length, hardly with "
                                   "their number).", lo=1, hi=100000, area="model")
    bc_lr: float = _f(1e-3, "bc / cvae-bc: Adam step size.", lo=0, lo_open=True, hi=1, area="model")
    gru_hidden: int = _f(128, "cvae-bc: hidden units of the 2-layer bidirectional GRU trajectory encoder.",
                         lo=4, hi=4096, area="model")
    # --- seeds and length ---------------------------------------------------------------
    seed: int = _f(0, "Seed of networks, rollouts and sampling.", lo=0, area="algorithm")
    iterations: int = _f(3000, "PPO iterations (one batch of rollouts and one update each).", lo=1, area="algorithm")
    # --- rollout ------------------------------------------------------------------------
    actors: int = _f(8, "Rollout workers (Ray actors in the ray runtime).", lo=1, hi=1024, area="algorithm")
    envs_per_actor: int = _f(1, "Environments each worker steps in one batch.", lo=1, hi=4096, area="algorithm")
    horizon: int = _f(128, "Steps each environment contributes per iteration (PPO horizon).", lo=1, hi=100000, area="algorithm")
    # --- networks -----------------------------------------------------------------------
    latent_dim: int = _f(2, "Dimension of the latent code z.", lo=1, hi=64, area="algorithm")
    hidden: int = _f(128, "Hidden units of every MLP (3 layers, ReLU).", lo=4, hi=4096, area="algorithm")
    window: int = _f(4, "Length (steps of (s, a)) of the expert windows the encoder reads.", lo=1, hi=1000, area="algorithm")
    log_std_init: float = _f(-0.5, "Initial log standard deviation of the Gaussian policy.",
                             lo=-10, hi=2, area="algorithm")
    log_std_min: float = _f(-5.0, "Lower clamp of the policy log standard deviation.", lo=-20, hi=0, area="algorithm")
    policy_components: int = _f(1, "Gaussians in the policy: 1 = one diagonal Gaussian (the paper); K > 1 = a "
                                "mixture of K with weights that depend on (s, z) and one shared log-std, for "
                                "demonstrations that do one of two things from the same state (a lane change "
                                "now or later).", lo=1, hi=16, area="algorithm")
    # --- PPO ----------------------------------------------------------------------------
    lr: float = _f(1e-4, "Adam step size of the joint policy+encoder optimizer.",
                   lo=0, lo_open=True, hi=1, area="algorithm")
    encoder_lr: float = _f(0.0, "Adam step size of the networks that the joint step trains besides the policy (the "
                           "encoder; InfoGAIL's posterior), as a second parameter group of its optimizer; 0 = lr, "
                           "one group (the paper: one step size).", lo=0, hi=1, area="algorithm")
    value_lr: float = _f(1e-4, "Adam step size of the value network.", lo=0, lo_open=True, hi=1, area="algorithm")
    lr_anneal: bool = _f(False, "Anneal lr, value_lr and disc_lr linearly to 0 over the run's iterations (the "
                         "paper: constant).", area="algorithm")
    average_decay: float = _f(0.0, "Decay of an exponential moving average of the policy and encoder weights, "
                              "taken after every update and used by evaluation and generation (training rolls "
                              "out the current weights); 0 = off, 0.99 weighs the last ~100 updates.",
                              lo=0, hi=0.9999, area="algorithm")
    epochs: int = _f(4, "PPO epochs over each batch.", lo=1, hi=10000, area="algorithm")
    minibatch: int = _f(64, "PPO minibatch size (samples).", lo=1, hi=10000000, area="algorithm")
    clip: float = _f(0.2, "PPO ratio clip.", lo=0, lo_open=True, hi=1, area="algorithm")
    gamma: float = _f(0.99, "Discount factor.", lo=0, hi=1, area="algorithm")
    gae_lambda: float = _f(0.95, "GAE lambda.", lo=0, hi=1, area="algorithm")
    ent_coef: float = _f(0.001, "lambda_H, weight of the policy entropy bonus.", lo=0, area="algorithm")
    reward_scale: float = _f(0.01, "Multiplier on the discriminator reward before GAE. Rewards near 0.7 per "
                             "step give returns near 65 at gamma 0.99, which a value net trained by Adam at "
                             "1e-4 takes thousands of iterations to reach; 0.01 keeps returns near 1.",
                             lo=0, lo_open=True, area="algorithm")
    max_grad_norm: float = _f(0.5, "Gradient norm clip of every optimizer (0 = off).", lo=0, area="algorithm")
    normalize_advantages: bool = _f(True, "Standardize advantages per minibatch.", area="algorithm")
    # --- cVAE and contrastive terms -------------------------------------------------------
    vae_coef: float = _f(1.0, "lambda_1, weight of the cVAE term (0 = no cVAE term).", lo=0, area="algorithm")
    kl_coef: float = _f(0.005, "beta, weight of KL(q(z|window) || N(0, I)) in the cVAE term.", lo=0, area="algorithm")
    vae_windows: int = _f(16, "Expert windows per joint step for the cVAE term.", lo=1, hi=100000, area="algorithm")
    vae_steps: int = _f(16, "(s, a) steps drawn from each window's whole trajectory for the cVAE NLL.",
                        lo=1, hi=10000, area="algorithm")
    sia_coef: float = _f(0.5, "lambda_2, weight of the contrastive loss (0 = ablation without it).",
                         lo=0, area="algorithm")
    sia_margin: float = _f(0.5, "Margin c of the contrastive loss.", lo=0, lo_open=True, area="algorithm")
    sia_pairs: int = _f(64, "Window pairs per joint step for the contrastive loss (half same, half different).",
                        lo=2, hi=100000, area="algorithm")
    prior_episodes: float = _f(0.0, "Share of rollout episodes whose code is drawn from the prior N(0, I) instead "
                               "of the encoder of an expert window, so the policy also learns (judged by the "
                               "discriminator) where prior samples land; 0 = the paper's model.",
                               lo=0, hi=1, area="algorithm")
    between_episodes: float = _f(0.0, "Share of rollout episodes whose code lies between two demonstrations': "
                                 "(1 - a) z_i + a z_j, z_i and z_j the mean codes of windows of two random "
                                 "demonstrations, a ~ U(0, 1); the discriminator judges them as it judges "
                                 "prior-coded episodes (an idea for the behaviour between modes; 0 = off).",
                                 lo=0, hi=1, area="algorithm")
    between_ends: str = _f("windows", "What a between-coded episode's code (between_episodes) lies between: the mean "
                           "codes of two random expert 'windows' (one window's code varies along its "
                           "demonstration, so these spread over each mode's whole region), or the address codes "
                           "of two random 'demonstrations' (the mean code of 8 windows spread over each, tight "
                           "around each mode's centre, where a slider between modes runs).",
                           choices=("windows", "demonstrations"), area="algorithm")
    between_info_coef: float = _f(0.0, "Weight of the encoder's judgement in the reward of between-coded episodes: "
                                  "each step of one earns between_info_coef * exp(-|z - m|^2 / (2 * "
                                  "between_info_scale^2)) on top of the discriminator's reward, m the mean of "
                                  "the encoder's mean codes of the policy's own windows over the episode so far, "
                                  "so a code between two modes' is asked for behaviour that the encoder places "
                                  "there (an idea for the behaviour between modes; 0 = off).",
                                  lo=0, hi=1e3, area="algorithm")
    between_info_scale: float = _f(0.5, "Length scale, in latent units, of between_info_coef's kernel.",
                                   lo=1e-3, hi=1e2, area="algorithm")
    start_from_code: bool = _f(False, "A user's .npz task: an episode coded from a demonstration's window starts at "
                               "that demonstration's first point, and a prior-coded one where the demonstration "
                               "whose code (the mean of 8 windows along it) is nearest starts (on by default for a .npz; "
                               "off: a random demonstration's first point, whatever the code, which data whose modes "
                               "start in different places cannot afford).",
                               area="algorithm")
    bootstrap_terminations: bool = _f(False, "Bootstrap through an environment's terminations as through its time "
                                      "limits: the learner adds gamma * V(final observation) instead of ending the "
                                      "return. The GAIL reward is positive at every step, so an ending costs the rest "
                                      "of it, and a policy learns to stay out of a goal whose reaching ends the "
                                      "episode (PointMaze); bootstrapping takes that cost away (an approximation of "
                                      "absorbing states).", area="algorithm")
    window_weighting: str = _f("windows", "How an expert window is drawn for the episodes' codes and the cVAE, MMD and "
                               "corrective terms: 'windows' (every window alike, so a mode's share grows with the "
                               "length of its demonstrations) or 'trajectories' (a demonstration uniformly, then a "
                               "window in it: each demonstration counts once).", choices=("windows", "trajectories"),
                               area="algorithm")
    episode_code: str = _f("window", "What one code stands for, in the episodes' codes, the cVAE, MMD and corrective "
                           "terms, the discriminator's expert codes and evaluation's posterior codes: one expert "
                           "'window' (z ~ q(z | window), the paper's), or a whole 'demonstration' (q's mean and "
                           "log-variance averaged over 8 windows spread along it). One window's code mostly says "
                           "where along its demonstration it lies, so the policy learns each mode's average "
                           "scale and speed; a demonstration's code says which demonstration it is (for data that "
                           "varies within a mode; where a mode's demonstrations are alike, as circle's or a "
                           "lane's, their codes spread by noise and precision falls; the contrastive term still "
                           "reads single windows).",
                           choices=("window", "demonstration"), area="algorithm")
    encoder_constants: str = _f("keep", "What the encoder does with observation columns that are constant within every "
                                "demonstration but differ between them (episode context the policy observes at every "
                                "step, such as a goal drawn at reset): 'keep' them in its windows, or 'hide' them (each "
                                "reads as its mean), so that a code says how a demonstration behaves and not which "
                                "episode it came from. A code that knows its episode's goal steers the policy wrong "
                                "from any other reset (maze3).", choices=("keep", "hide"), area="algorithm")
    encoder_hide: str = _f("", "Observation columns the encoder never sees, comma-separated indices (e.g. '0,1'), "
                           "besides the episode constants that encoder_constants hides: each reads as its mean. "
                           "For a feature that says where the episode is rather than how it is driven, such as "
                           "highway-styles' absolute ego position: a code that knows its demonstration's lane "
                           "steers toward that lane from any other start.", area="algorithm")
    mmd_coef: float = _f(10.0, "Weight of MMD^2 between the encoder means of expert windows (all together: the "
                         "aggregate posterior) and N(0, I), so that prior samples land where the policy learned "
                         "(0 = off, the paper's model; see the README's quality results).", lo=0, area="algorithm")
    mmd_codes: str = _f("means", "What the MMD term compares with N(0, I): the encoder 'means' of the windows, or "
                        "codes 'sampled' from q(z | window).", choices=("means", "sampled"), area="algorithm")
    disc_codes: str = _f("means", "The code the discriminator sees with an expert step: the 'means' of q(z | "
                         "window) for a window of its trajectory, or a code 'sampled' from it, as the policy's "
                         "episodes get theirs (so that the code's noise cannot tell the two apart; it matters "
                         "where q is wide, as in the unused dimensions of a large latent).",
                         choices=("means", "sampled"), area="algorithm")
    mmd_windows: int = _f(128, "Expert windows (and as many prior samples) per joint step for the MMD term.",
                          lo=2, hi=100000, area="algorithm")
    corrective_coef: float = _f(0.2, "Weight of the corrective term: the policy's NLL, at expert states moved off "
                                "the path (their history translated across it), of the action that steps back to the "
                                "expert's next position; demonstrations alone never show a way back (0 = off, the "
                                "paper's model; see the README's quality results).", lo=0, area="algorithm")
    corrective_scale: float = _f(1.0, "Standard deviation, per axis, of the corrective term's offsets, in units of the "
                                 "mean length of an expert step.", lo=0, lo_open=True, hi=1000, area="algorithm")
    corrective_drift: float = _f(0.5, "Standard deviation, per axis, of how fast the corrective term's translated "
                                 "histories drift across the path per step back in time, in units of the mean "
                                 "length of an expert step (0 = the whole history shifted alike).", lo=0, hi=1000,
                                 area="algorithm")
    corrective_gain: float = _f(1.0, "Gain of the corrective term's pull: its label is the move m - gain * delta, the "
                                "expert's move less that share of the offset delta, so that below 1 the pull grows "
                                "with the offset over about 1 / gain steps instead of turning straight back within "
                                "one (an idea for the behaviour between modes; 1 = the step back to the expert's "
                                "next position).", lo=0, lo_open=True, hi=1, area="algorithm")
    corrective_windows: int = _f(16, "Expert windows (for the codes) per joint step for the corrective term.",
                                 lo=1, hi=100000, area="algorithm")
    corrective_steps: int = _f(8, "Translated (s, a) steps drawn from each corrective window's trajectory.",
                               lo=1, hi=10000, area="algorithm")
    blend_coef: float = _f(0.0, "Weight of the blend term: on the segment between two modes' centres in the latent "
                           "space (k-means of the encoder means of expert windows, k by silhouette, found again "
                           "every 10 updates), the policy's action at an expert state is asked to be the same blend "
                           "of its actions at the two centres, so that a slider between modes passes through "
                           "in-between behaviour (an idea for the behaviour between modes; 0 = off).",
                           lo=0, area="algorithm")
    blend_states: str = _f("experts", "Where the blend term asks for its blends: at 'experts' states, or at the "
                           "states of the update's own 'rollouts' (where codes between modes take the policy).",
                           choices=("experts", "rollouts"), area="algorithm")
    blend_pairs: int = _f(64, "Codes on centre segments per joint step for the blend term (4 expert states each).",
                          lo=1, hi=100000, area="algorithm")
    # --- discriminator ------------------------------------------------------------------
    discriminator: str = _f("vail", "Discriminator: 'vail' (information bottleneck) or 'gail' (plain).",
                            choices=("vail", "gail"), area="algorithm")
    disc_lr: float = _f(4e-4, "Adam step size of the discriminator (the paper: 1e-4, as the policy; at 4e-4 prior "
                        "samples reproduce the demonstrations more often: the README's quality results).",
                        lo=0, lo_open=True, hi=1, area="algorithm")
    disc_grad_penalty: float = _f(0.0, "Weight of a zero-centred gradient penalty on the discriminator: the mean "
                                  "squared norm of the logit's gradient with respect to its normalized input "
                                  "[obs, action, code], at random points between an expert and a policy row. It "
                                  "bounds how sharply D can separate them, so the reward changes smoothly off the "
                                  "demonstrations; 0 = off.", lo=0, hi=1e6, area="algorithm")
    disc_epochs: int = _f(1, "Discriminator passes over each policy batch.", lo=1, hi=10000, area="algorithm")
    disc_minibatch: int = _f(128, "Discriminator minibatch (policy samples; as many expert samples).",
                             lo=1, hi=10000000, area="algorithm")
    vail_dim: int = _f(32, "Size of the VAIL bottleneck u.", lo=1, hi=4096, area="algorithm")
    vail_ic: float = _f(0.5, "I_c, the VAIL information constraint.", lo=0, area="algorithm")
    vail_beta_lr: float = _f(1e-5, "alpha_beta, step of the VAIL dual update of beta.", lo=0, area="algorithm")
    vail_beta_init: float = _f(0.0, "Initial VAIL beta.", lo=0, area="algorithm")
    # --- runtime ------------------------------------------------------------------------
    runtime: str = _f("ray", "Runtime: 'ray' (distributed actor-learner; local mode when no cluster address) or 'inline' (one process, for debugging).",
                      choices=("inline", "ray"), area="runtime")
    mode: str = _f("pipelined", "Ray runtime: 'pipelined' (default; actors roll out "
                   "with version v while the learner builds v+1 from the rollouts of v-1: overlapped and still "
                   "reproducible), 'sync' (exact on-policy PPO, reproducible; one core idles in turn) or 'async' "
                   "(overlap with a bounded, variable lag; not reproducible).",
                   choices=("sync", "pipelined", "async"), area="runtime")
    max_policy_lag: int = _f(2, "async: rollouts more than this many versions behind are dropped (and counted).",
                             lo=0, area="runtime")
    metrics_port: int = _f(9400, "Prometheus /metrics port of the learner (0 = pick a free one, -1 = off).",
                           lo=-1, hi=65535, area="runtime")
    metrics_address: str = _f("127.0.0.1", "Address the /metrics endpoint binds to.", area="runtime")
    bind_address: str = _f("127.0.0.1", "Interface the learner's trajectory socket binds to (cluster mode: "
                           "an address the actors can reach).", area="runtime")
    curve: bool = _f(False, "Encrypt and authenticate the trajectory stream with ZeroMQ CURVE in local mode too "
                     "(cluster mode always does, see allow_plain_stream): a server key and one client key per "
                     "actor index made per run, handed to the actors through Ray; only those keys are admitted, "
                     "and a message must come from the key of the actor it names.", area="runtime")
    allow_plain_stream: bool = _f(False, "Cluster mode: send trajectories without CURVE (anyone who reaches the "
                                  "socket could then inject rollouts). Only for a private network.", area="runtime")
    allow_unauthenticated_ray: bool = _f(False, "Cluster mode: start even though RAY_AUTH_MODE=disabled (Ray's "
                                         "token authentication off). Only for a private network.", area="runtime")
    actor_timeout_s: float = _f(120.0, "A rollout not answered within this many seconds marks its actor hung; "
                                "it is killed and restarted.", lo=1, area="runtime")
    max_restarts: int = _f(3, "Ray restarts of a failed actor before it is replaced by a new one.",
                           lo=0, area="runtime")
    actor_num_cpus: float = _f(0.25, "CPUs Ray reserves per rollout actor (8 x 0.25 fills 2 cores).",
                               lo=0, hi=64, area="runtime")
    actor_nice: int = _f(5, "Scheduling niceness added to each rollout actor process (0 = none). Where actors "
                         "share cores with the learner, the learner is the bottleneck; a lower priority for the "
                         "actors keeps it from waiting on them.", lo=0, hi=19, area="runtime")
    actor_gate: bool = _f(False, "Local mode: at most ray_num_cpus actors step their environments at once (one "
                          "file lock per core; the others wait their turn). On by default on the simulator tasks "
                          "(maze3, highway-styles, gym:), where eight actors time-sharing two cores step ~15 % "
                          "slower than two; off where the learner is the bottleneck (on circle it halved the "
                          "env steps/s beside other runs). No effect on a cluster.", area="runtime")
    ray_num_cpus: int = _f(2, "CPUs of the single-node Ray that local mode starts.", lo=1, hi=4096, area="runtime")
    ray_object_store_mb: int = _f(0, "Object store (MiB) of the single-node Ray that local mode starts; 0 = sized "
                                  "to the task (3 x its expert arrays + 64, at least 128).", lo=0, hi=1 << 20,
                                  area="runtime")
    torch_threads: int = _f(1, "torch intra-op threads of the learner.", lo=1, hi=256, area="runtime")
    compile: str = _f("auto", "Compile the learner's joint and discriminator steps with torch.compile: 'on', 'off', "
                      "or 'auto' (on for runs of 500 or more iterations; compiling costs ~30 s once per process "
                      "and about halves an update on a CPU). Same losses either way; a failed compile falls back.",
                      choices=("auto", "on", "off"), area="runtime")
    checkpoint_every: int = _f(100, "Write a checkpoint every this many iterations.", lo=1, area="runtime")
    keep_checkpoints: int = _f(3, "Checkpoints kept in the run directory.", lo=1, area="runtime")
    log_every: int = _f(10, "Print a progress line every this many iterations.", lo=1, area="runtime")
    tensorboard: bool = _f(True, "Also write every metric as TensorBoard events into RUN_DIR/tensorboard/ (where the "
                           "tensorboard package is installed; `tensorboard --logdir runs/` shows them).",
                           area="runtime")
    # --- evaluation ---------------------------------------------------------------------
    eval_every: int = _f(250, "Quick evaluation every this many iterations during training (precision and mode "
                         "shares as `mmgail eval` computes them, S-MSE and R-MSE on eval_quick held-out "
                         "trajectories): metrics.jsonl, TensorBoard, Prometheus, and eval's fig_quality_curve.png; "
                         "0 = off. Each run's last line says what they cost (see docs/time_to_quality_2026-12-20.md).",
                         lo=0, area="evaluation")
    until: str = _f("", "Stop early once the quick evaluation (eval_every) meets every bar twice in a row: "
                    "comma-separated METRIC=VALUE, METRIC one of precision, min_mode_share, silhouette (at least "
                    "VALUE) or s_mse, r_mse (at most VALUE, unscaled); e.g. 'precision=0.9,s_mse=1e-4'. "
                    "'' = run all iterations.", area="evaluation")
    eval_quick: int = _f(16, "Held-out trajectories (a new random draw at each quick evaluation) whose S-MSE and "
                         "R-MSE the quick evaluation scores, each against eval_samples samples as in `mmgail eval`; "
                         "its precision and mode shares use eval_samples prior samples against eval_trajectories "
                         "held-out trajectories, as `mmgail eval` does. On a Gymnasium task: trajectories and "
                         "samples of the whole quick evaluation.", lo=1, hi=10000, area="evaluation")
    eval_trajectories: int = _f(256, "Held-out expert trajectories used by R-MSE/S-MSE.", lo=1, hi=100000, area="evaluation")
    eval_samples: int = _f(256, "Reconstructions (R-MSE) and prior samples (S-MSE) per trajectory.",
                           lo=1, hi=100000, area="evaluation")
    eval_precision_mse: float = _f(1e-3, "Precision threshold: a prior sample counts as precise when its rollout "
                                   "is within this MSE (normalized coordinates) of some held-out demonstration.",
                                   lo=0, lo_open=True, hi=1, area="evaluation")
    eval_component: str = _f("sample", "With policy_components > 1, the component evaluation and generation "
                             "act with: 'sample' (drawn by its weight, seeded) or 'likeliest'.",
                             choices=("sample", "likeliest"), area="evaluation")
    eval_deterministic: bool = _f(True, "Evaluate and generate with the policy mean, a mixture's with its "
                                  "chosen component's mean (no action noise).",
                                  area="evaluation")
    eval_interpolation_codes: int = _f(11, "Codes on the segment between two modes' mean codes that `mmgail "
                                       "eval` rolls out per pair of modes (ends included) to measure how the "
                                       "behaviour changes between them.", lo=2, hi=1000, area="evaluation")

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_value(f, getattr(self, f.name))
        if self.minibatch > self.actors * self.envs_per_actor * self.horizon:
            raise ConfigError(
                f"minibatch={self.minibatch} is larger than one batch "
                f"(actors*envs_per_actor*horizon = {self.actors * self.envs_per_actor * self.horizon})")
        if self.batch_size > MAX_BATCH_STEPS:
            raise ConfigError(f"actors*envs_per_actor*horizon = {self.batch_size:,} steps per iteration is more than "
                              f"{MAX_BATCH_STEPS:,} (memory); lower horizon, actors or envs_per_actor")
        if self.log_std_init < self.log_std_min:
            raise ConfigError(f"log_std_init={self.log_std_init} is below log_std_min={self.log_std_min}")
        if self.prior_episodes + self.between_episodes > 1:
            raise ConfigError(f"prior_episodes={self.prior_episodes} + between_episodes={self.between_episodes} "
                              "is more than every episode")
        if self.between_info_coef > 0 and self.between_episodes == 0:
            raise ConfigError(f"between_info_coef={self.between_info_coef} rewards between-coded episodes, and "
                              "between_episodes=0 makes none; set between_episodes > 0 or between_info_coef=0")
        parse_columns(self.encoder_hide)
        for key, owner in task_options(self.env).items():
            value, default = getattr(self, key), TrainConfig.__dataclass_fields__[key].default
            if value != default:
                raise ConfigError(f"{key}={value!r} is an option of the task {owner!r} only; env={self.env!r} "
                                  f"takes {key}={default!r}")
        if self.lane_features and not self.leader_features:
            raise ConfigError("lane_features=True needs leader_features=True (its columns follow the car ahead's); "
                              "for the stock 20-column observation set leader_features=false, lane_features=false "
                              "and encoder_hide=0,1,5,9,13,17")
        if self.until:
            parse_until(self.until)
            if not self.eval_every:
                raise ConfigError(f"until={self.until!r} needs the quick evaluation: set eval_every > 0 "
                                  "(e.g. --set eval_every=100)")

    @property
    def total_iterations(self) -> int:
        """Length of a run of this model: PPO iterations, or gradient steps for bc / cvae-bc."""
        return int(getattr(self, model_spec(self.model).iterations_key))

    # --- building ---------------------------------------------------------------------------
    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], *, origin: str = "config", saved: bool = False) -> "TrainConfig":
        """Build from a flat mapping (TOML tables are flattened: ``[ppo] clip = 0.1`` is ``clip``).
        A key the mapping leaves out takes its task's default (the task registry's ``defaults``,
        ``common/tasks.py``), if the task has one, else the field's. A mapping that names ``demos``
        and no ``env`` trains on the environment the demonstrations record (``env = "gym"``).

        ``saved``: the mapping is a run's resolved config (its ``config.toml``, a checkpoint's), which
        holds every key there was when the run started; a key it leaves out came later and takes the
        field's default, which is how the run was made (a task default may since have changed)."""
        flat = _flatten(data, origin)
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(flat) - set(known))
        if unknown:
            raise ConfigError(f"{origin}: unknown key(s) {', '.join(repr(k) for k in unknown)}; "
                              f"known keys: {', '.join(sorted(known))}")
        values = {k: _coerce(known[k], v, origin) for k, v in flat.items()}
        if values.get("demos") and "env" not in values:
            values["env"] = DEMOS_TASK      # the environment that the demonstrations record
        task = values.get("env", known["env"].default)
        if not saved:
            values = {**task_defaults(task), **values}
        return cls(**values)

    @classmethod
    def load(cls, path: str | Path | None = None, overrides: list[str] | None = None, *, saved: bool = False,
             **cli: Any) -> "TrainConfig":
        """Defaults <- TOML file <- explicit CLI flags (``cli``, None = not given) <- ``--set`` items.
        ``saved``: the file is a run's resolved ``config.toml`` (see :meth:`from_mapping`)."""
        data: dict[str, Any] = {}
        if path is not None:
            p = Path(path)
            try:
                with p.open("rb") as fh:
                    data.update(_flatten(tomllib.load(fh), str(p)))
            except FileNotFoundError:
                raise ConfigError(f"config file {p} does not exist") from None
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
                raise ConfigError(f"config file {p} is not valid TOML: {exc}") from None
            except RecursionError:
                raise ConfigError(f"config file {p} nests tables too deeply") from None
            except OSError as exc:
                raise ConfigError(f"config file {p} cannot be read: {exc.strerror or exc}") from None
        data.update({k: v for k, v in cli.items() if v is not None})
        for item in overrides or []:
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep or not key:
                raise ConfigError(f"--set {item!r}: expected key=value")
            data[key] = _parse_set_value(cls, key, raw.strip())
        return cls.from_mapping(data, origin="config", saved=saved)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        lines = ["# mmgail training configuration (resolved)"]
        for f in fields(self):
            lines.append(f"# {f.metadata['doc']}")
            lines.append(f"{f.name} = {_toml_value(getattr(self, f.name))}")
        return "\n".join(lines) + "\n"

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)

    def with_absolute_paths(self) -> "TrainConfig":
        """The same config with the files it names made absolute (a demonstration ``.npz`` as
        ``env``, a ``demos`` path, a ``motion_source`` file or directory), so that a run's
        ``config.toml`` finds its data from any working directory. Names that are not paths
        here stay: a task name, ``procedural``, and a Minari dataset id (``demos`` that is not an
        ``.npz`` and not an existing file or directory, or a dataset under the local datasets
        root, ``MINARI_DATASETS_PATH``, which the reader looks at first)."""
        changes = {}
        for key in ("env", "demos", "motion_source"):
            value = getattr(self, key)
            if not value or value == "procedural" or Path(value).is_absolute():
                continue
            local_id = key == "demos" and (minari_root() / value / "data").is_dir()
            if (key == "env" and value.endswith(".npz")) or \
                    (key == "demos" and not local_id and (value.endswith(".npz") or Path(value).exists())) or \
                    (key == "motion_source" and Path(value).exists()):
                changes[key] = str(Path(value).resolve())
        return dataclasses.replace(self, **changes) if changes else self

    @property
    def batch_size(self) -> int:
        return self.actors * self.envs_per_actor * self.horizon


def minari_root() -> Path:
    """Minari's local datasets root: ``MINARI_DATASETS_PATH`` or ``~/.minari/datasets`` (unlike
    ``minari.storage.get_dataset_path`` this creates nothing)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env is not None else Path(os.path.expanduser("~")) / ".minari" / "datasets"


def keys_by_area() -> dict[str, tuple[str, ...]]:
    """Every config key under its area, areas in the order of :data:`AREAS`, keys in field order."""
    grouped: dict[str, list[str]] = {area: [] for area in AREAS}
    for f in fields(TrainConfig):
        grouped[f.metadata["area"]].append(f.name)
    return {area: tuple(names) for area, names in grouped.items()}


def describe_keys() -> str:
    """Every key with its default and doc under a heading per area (the epilog of ``--help``)."""
    by_name = {f.name: f for f in fields(TrainConfig)}
    blocks = ["Grouped by area. Names are flat: a key may sit under any TOML table, or none."]
    for area, names in keys_by_area().items():
        lines = [f"[{area}] {AREA_TITLES[area]}"]
        for name in names:
            f = by_name[name]
            per_task = "".join(f"; {t.usage}: {dict(t.defaults)[name]!r}" for t in TASKS.values()
                               if name in dict(t.defaults))
            lines.append(f"  {f.name} = {f.default!r}{per_task}\n      {f.metadata['doc']}")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


# ---------------------------------------------------------------------------------------------
def _flatten(data: Mapping[str, Any], origin: str, prefix: str = "", depth: int = 0) -> dict[str, Any]:
    if depth > 8:
        raise ConfigError(f"{origin}: tables nested more than 8 deep; keys are flat, tables only group them")
    flat: dict[str, Any] = {}
    for k, v in data.items():
        # tables only group keys; names stay flat, so a name may appear once in the whole file
        items = _flatten(v, origin, prefix, depth + 1).items() if isinstance(v, Mapping) else [(k, v)]
        for name, value in items:
            if name in flat:
                raise ConfigError(f"{origin}: key {name!r} given twice")
            flat[name] = value
    return flat


def _parse_set_value(cls, key: str, raw: str) -> Any:
    """A ``--set`` value: the text itself for a string key (``encoder_hide=1`` is the column list
    ``"1"``, not the number 1), else read as TOML would read a bare scalar."""
    f = next((f for f in dataclasses.fields(cls) if f.name == key), None)
    if f is not None and (f.type if isinstance(f.type, str) else f.type.__name__) == "str":
        return _unquote(raw)
    return _parse_scalar(raw)


def _unquote(raw: str) -> str:
    """``'text'`` or ``"text"`` -> ``text``; anything else as it is."""
    return raw[1:-1] if len(raw) >= 2 and raw[0] == raw[-1] and raw[0] in "'\"" else raw


def _parse_scalar(raw: str) -> Any:
    low = raw.lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return int(raw)
    except ValueError:
        pass
    try:
        return float(raw)
    except ValueError:
        pass
    return _unquote(raw)


def _coerce(f: dataclasses.Field, v: Any, origin: str) -> Any:
    typ = f.type if isinstance(f.type, str) else f.type.__name__
    if typ == "bool":
        if isinstance(v, bool):
            return v
        raise ConfigError(f"{origin}: {f.name}={v!r} must be true or false")
    if typ == "int":
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not v.is_integer()):
            raise ConfigError(f"{origin}: {f.name}={v!r} must be an integer")
        return int(v)
    if typ == "float":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{origin}: {f.name}={v!r} must be a number")
        return float(v)
    if typ == "str":
        if not isinstance(v, str):
            raise ConfigError(f"{origin}: {f.name}={v!r} must be a string")
        return v
    raise AssertionError(f"unhandled config type {typ}")  # pragma: no cover


_TYPES = {"bool": (bool,), "int": (int,), "float": (int, float), "str": (str,)}


INT_MAX = 2**31 - 1
MAX_BATCH_STEPS = 4_000_000
"""Largest rollout batch (actors x envs_per_actor x horizon): about 0.5 GB of arrays on the learner."""
"""Upper bound of every integer key without a tighter one."""


def _check_value(f: dataclasses.Field, v: Any) -> None:
    m = f.metadata
    typ = f.type if isinstance(f.type, str) else f.type.__name__
    if not isinstance(v, _TYPES[typ]) or (typ != "bool" and isinstance(v, bool)):
        raise ConfigError(f"{f.name}={v!r} must be of type {typ}")
    if isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"{f.name}={v!r} must be finite")
    if m.get("choices") is not None and v not in m["choices"]:
        raise ConfigError(f"{f.name}={v!r} is not one of {', '.join(map(repr, m['choices']))}")
    lo, hi = m.get("lo"), m.get("hi")
    if hi is None and isinstance(v, int) and not isinstance(v, bool):
        hi = INT_MAX        # every count and seed fits 32 bits (numpy seeds, array sizes)
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        if lo is not None and (v < lo or (m.get("lo_open") and v <= lo)):
            rel = ">" if m.get("lo_open") else ">="
            rng = f"{rel} {lo}" + (f" and <= {hi}" if hi is not None else "")
            raise ConfigError(f"{f.name}={v!r} out of range: must be {rng}")
        if hi is not None and v > hi:
            raise ConfigError(f"{f.name}={v!r} out of range: must be <= {hi}")
    if f.name == "env_kwargs" and v:
        try:
            parsed = json.loads(v)
        except ValueError as exc:
            raise ConfigError(f"env_kwargs={v!r} is not valid JSON ({exc})") from None
        if not isinstance(parsed, dict):
            raise ConfigError(f"env_kwargs={v!r} must be a JSON object (keyword: value, ...)")
    if f.name == "env":
        try:
            task_entry(v)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)   # JSON string escapes are valid TOML basic-string escapes
    return repr(v)
