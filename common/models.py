"""The model registry: every trainable model of mmgail (ours and the paper's baselines) as data.

A model is a choice of parts, not a branch in the learner:

- ``latent``: where the policy's code z comes from while training. ``"encoder"``: z ~ q(z | an
  expert window) through the window encoder, so the PPO term trains the encoder too;
  ``"prior"``: z ~ N(0, I) and the discriminator sees no code, D(s, a); ``"trajectory"``: z ~
  q(z | a whole expert trajectory) through a GRU (behaviour cloning only, no actors).
- ``joint_terms``: the loss terms the joint policy + encoder step adds to PPO (implemented in
  ``learner/algo/terms.py`` under these names, each with its weight in the config).
- ``reward``: the parts summed into the policy reward (``learner/algo/rewards.py``).
- ``trainer``: ``"adversarial"`` (actors roll out, the discriminator relabels rewards, PPO) or
  ``"bc"`` (maximum likelihood on expert data, no actors), with ``bc_objective`` naming its loss.
- ``codes``: the network that maps data to a code for R-MSE and the latent plots (``None``: the
  model has no encoder, so it has no R-MSE).
- ``extra_nets``, ``joint_params``, ``bc_params``, ``trained``: which networks exist beyond the
  shared set (policy, value, discriminator, window encoder), which ones each optimizer steps, and
  which ones the model actually trains (its model size).

This module is plain data with no torch, so the config (``common.config``) validates ``model``
and the run length against it; model names appear nowhere else in the code.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class ModelSpec:
    name: str
    label: str
    summary: str
    trainer: str                           # "adversarial" | "bc"
    latent: str = "encoder"                # "encoder" | "prior" | "trajectory"
    joint_terms: tuple[str, ...] = ()
    reward: tuple[str, ...] = ("gail",)
    bc_objective: str | None = None        # "prior_nll" | "trajectory_cvae" (trainer "bc")
    codes: str | None = None               # "encoder" | "posterior" | "trajectory" | None
    extra_nets: tuple[str, ...] = ()       # "posterior" | "traj_encoder"
    joint_params: tuple[str, ...] = ("policy", "encoder")
    bc_params: tuple[str, ...] = ()
    trained: tuple[str, ...] = ()
    iterations_key: str = "iterations"     # config key holding the run's length

    def __post_init__(self) -> None:
        if self.trainer not in ("adversarial", "bc"):
            raise ValueError(f"model {self.name!r}: trainer={self.trainer!r}; expected 'adversarial' or 'bc'")
        if self.latent not in ("encoder", "prior", "trajectory"):
            raise ValueError(f"model {self.name!r}: latent={self.latent!r}; expected 'encoder', 'prior' or "
                             "'trajectory'")
        if (self.trainer == "bc") != (self.bc_objective is not None):
            raise ValueError(f"model {self.name!r}: a bc_objective belongs to exactly the 'bc' trainer")

    @property
    def latent_from_prior(self) -> bool:
        return self.latent == "prior"

    @property
    def has_encoder(self) -> bool:
        """Whether the model maps data to codes (and so has an R-MSE)."""
        return self.codes is not None

    @property
    def run_suffix(self) -> str:
        """What the model adds to a default run directory name (nothing for the default model)."""
        return "" if self.name == DEFAULT_MODEL else f"-{self.name}"


_ADVERSARIAL = ("policy", "value", "disc")

REGISTRY: dict[str, ModelSpec] = {spec.name: spec for spec in (
    ModelSpec(name="bc", label="BC", trainer="bc",
              summary="maximum likelihood, z from the prior",
              latent="prior", bc_objective="prior_nll", bc_params=("policy",), trained=("policy",),
              iterations_key="bc_iterations"),
    ModelSpec(name="cvae-bc", label="cVAE-BC", trainer="bc",
              summary="cVAE with a bidirectional-GRU trajectory encoder, the policy as decoder",
              latent="trajectory", bc_objective="trajectory_cvae", codes="trajectory", extra_nets=("traj_encoder",),
              bc_params=("policy", "traj_encoder"), trained=("policy", "traj_encoder"),
              iterations_key="cvae_bc_iterations"),
    ModelSpec(name="gail", label="GAIL", trainer="adversarial",
              summary="z from the prior, no encoder",
              latent="prior", trained=_ADVERSARIAL),
    ModelSpec(name="infogail", label="InfoGAIL", trainer="adversarial",
              summary="z from the prior, posterior q(z|window) and a mutual-information reward",
              latent="prior", joint_terms=("posterior",), reward=("gail", "info"), codes="posterior",
              extra_nets=("posterior",), joint_params=("policy", "encoder", "posterior"),
              trained=_ADVERSARIAL + ("posterior",)),
    ModelSpec(name="ours-no-sia", label="Ours w/o L_sia", trainer="adversarial",
              summary="without the contrastive loss",
              latent="encoder", joint_terms=("cvae",), codes="encoder",
              trained=_ADVERSARIAL + ("encoder",)),
    ModelSpec(name="ours", label="Ours", trainer="adversarial",
              summary="GAIL+VAIL+cVAE+contrastive",
              latent="encoder", joint_terms=("cvae", "contrastive"), codes="encoder",
              trained=_ADVERSARIAL + ("encoder",)),
)}

DEFAULT_MODEL = "ours"
MODEL_NAMES: tuple[str, ...] = tuple(REGISTRY)
"""Every model, in the order of the paper's tables (baselines first, ours last)."""


def model_spec(name: str) -> ModelSpec:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {', '.join(MODEL_NAMES)}") from None


def describe_models() -> str:
    return ", ".join(f"'{s.name}' ({s.summary})" for s in REGISTRY.values())
