"""The model registry: every trainable model of mmgail (ours and the paper's baselines) as data.

A model is a choice of parts, not a branch in the learner:

- ``latent``: where the policy's code z comes from while training. ``"encoder"``: z ~ q(z | an
  expert window) through the window encoder, so the PPO term trains the encoder too;
  ``"prior"``: z ~ N(0, I) and the discriminator sees no code, D(s, a); ``"trajectory"``: z ~
  q(z | a whole expert trajectory) through a GRU (behaviour cloning only, no actors).
- ``joint_terms``: the loss terms the joint policy + encoder step adds to PPO (implemented in
  ``learner/algo/terms.py`` under these names, each with its weight in the config).
- ``reward``: the parts summed into the policy reward (``learner/algo/adversarial.py``).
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
    # the paper's reference numbers (Tables 1 and 2, x 1e-3; model size in MB), by task
    paper_r_mse: tuple[tuple[str, float], ...] = ()
    paper_s_mse: tuple[tuple[str, float], ...] = ()
    paper_size_mb: float | None = None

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

    def paper(self, metric: str, env: str) -> float | None:
        """The paper's R-MSE (``metric="r_mse"``) or S-MSE (``"s_mse"``) of this model on ``env``."""
        return dict(getattr(self, f"paper_{metric}")).get(env)

    @property
    def run_suffix(self) -> str:
        """What the model adds to a default run directory name (nothing for the default model)."""
        return "" if self.name == DEFAULT_MODEL else f"-{self.name}"


_ADVERSARIAL = ("policy", "value", "disc")

REGISTRY: dict[str, ModelSpec] = {spec.name: spec for spec in (
    ModelSpec(name="bc", label="BC", trainer="bc",
              summary="maximum likelihood, z from the prior",
              latent="prior", bc_objective="prior_nll", bc_params=("policy",), trained=("policy",),
              iterations_key="bc_iterations",
              paper_s_mse=(("circle", 41.856), ("traffic", 0.243), ("motion", 12.238)), paper_size_mb=0.070),
    ModelSpec(name="cvae-bc", label="cVAE-BC", trainer="bc",
              summary="cVAE with a bidirectional-GRU trajectory encoder, the policy as decoder",
              latent="trajectory", bc_objective="trajectory_cvae", codes="trajectory", extra_nets=("traj_encoder",),
              bc_params=("policy", "traj_encoder"), trained=("policy", "traj_encoder"),
              iterations_key="cvae_bc_iterations",
              paper_r_mse=(("circle", 54.252), ("traffic", 48.814), ("motion", 8.858)),
              paper_s_mse=(("circle", 29.532), ("traffic", 8.907), ("motion", 9.429)), paper_size_mb=1.625),
    ModelSpec(name="gail", label="GAIL", trainer="adversarial",
              summary="z from the prior, no encoder",
              latent="prior", trained=_ADVERSARIAL,
              paper_s_mse=(("circle", 22.142), ("traffic", 0.544), ("motion", 8.522)), paper_size_mb=0.209),
    ModelSpec(name="infogail", label="InfoGAIL", trainer="adversarial",
              summary="z from the prior, posterior q(z|window) and a mutual-information reward",
              latent="prior", joint_terms=("posterior",), reward=("gail", "info"), codes="posterior",
              extra_nets=("posterior",), joint_params=("policy", "encoder", "posterior"),
              trained=_ADVERSARIAL + ("posterior",),
              paper_r_mse=(("circle", 2.628), ("traffic", 0.109), ("motion", 7.952)),
              paper_s_mse=(("circle", 0.699), ("traffic", 0.077), ("motion", 7.823)), paper_size_mb=0.280),
    ModelSpec(name="ours-no-sia", label="Ours w/o L_sia", trainer="adversarial",
              summary="without the contrastive loss",
              latent="encoder", joint_terms=("cvae", "mmd", "corrective"), codes="encoder",
              trained=_ADVERSARIAL + ("encoder",),
              paper_r_mse=(("circle", 67.075), ("traffic", 1.102), ("motion", 7.245)),
              paper_s_mse=(("circle", 66.970), ("traffic", 2.679), ("motion", 8.915)), paper_size_mb=0.282),
    ModelSpec(name="ours", label="Ours", trainer="adversarial",
              summary="GAIL+VAIL+cVAE+contrastive",
              latent="encoder", joint_terms=("cvae", "contrastive", "mmd", "corrective", "blend"), codes="encoder",
              trained=_ADVERSARIAL + ("encoder",),
              paper_r_mse=(("circle", 0.156), ("traffic", 0.040), ("motion", 5.481)),
              paper_s_mse=(("circle", 0.076), ("traffic", 0.046), ("motion", 7.354)), paper_size_mb=0.282),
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
