"""What every trainer updates and a checkpoint keeps: :class:`LearnerState`."""

from __future__ import annotations

import json
from typing import Sequence

import numpy as np
import torch

from common.config import ConfigError, TrainConfig, parse_columns
from common.envs import KinematicSpec
from common.expert_arrays import CODE_WINDOWS, ExpertArrays, episode_constant_columns
from common.models import model_spec
from learner.algo.adversarial import make_disc_objective
from learner.algo.averaging import WeightAverage
from learner.algo.networks import Dims, Nets
from learner.algo.sampler import ExpertSampler


def build_nets(cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> Nets:
    dims = Dims(obs_dim=spec.obs_dim, act_dim=spec.act_dim, latent_dim=cfg.latent_dim,
                window=cfg.window, hidden=cfg.hidden)
    return Nets(dims, obs_mean=expert.states.mean(0), obs_std=expert.states.std(0),
                act_mean=expert.actions.mean(0), act_std=expert.actions.std(0),
                log_std_init=cfg.log_std_init, log_std_min=cfg.log_std_min, policy_components=cfg.policy_components,
                policy_pick=cfg.eval_component,
                disc_kind=cfg.discriminator, vail_dim=cfg.vail_dim, model=model_spec(cfg.model),
                gru_hidden=cfg.gru_hidden, encoder_hidden_columns=encoder_hidden_columns(cfg, expert),
                code_per=CODE_WINDOWS[cfg.episode_code])


def encoder_hidden_columns(cfg: TrainConfig, expert: ExpertArrays) -> tuple[int, ...]:
    """The observation columns the encoder does not see: the episode constants under
    ``encoder_constants = "hide"`` (none under ``"keep"``) and those ``encoder_hide`` names."""
    named = parse_columns(cfg.encoder_hide)
    obs_dim = expert.states.shape[1]
    if named and named[-1] >= obs_dim:
        raise ConfigError(f"encoder_hide: column {named[-1]} does not exist: the observation has {obs_dim} "
                          f"columns (0-{obs_dim - 1}); a task's default names the columns of its default "
                          f"observation, so set encoder_hide too where an option removes columns")
    constants = episode_constant_columns(expert) if cfg.encoder_constants == "hide" else ()
    return tuple(sorted(set(constants) | set(named)))


def _params(nets: Nets, names: Sequence[str]) -> list[torch.nn.Parameter]:
    """The parameters of the named networks, each once (the normalizers are shared buffers)."""
    found = {id(p): p for n in names for p in getattr(nets, n).parameters()}
    return list(found.values())


OPTIMIZERS = {"adversarial": ("pe", "v", "d"), "bc": ("bc",)}
"""The optimizers of each trainer kind: ``pe`` steps the model's ``joint_params`` (policy, encoder,
posterior), ``v`` the value net, ``d`` the discriminator, ``bc`` the model's ``bc_params``."""


class LearnerState:
    """The networks, one Adam per parameter group of the model's registry row (``OPTIMIZERS``), the
    discriminator objective (it holds VAIL's beta), the random state, the policy version and the
    count of skipped gradient steps; ``state_dict`` / ``load_state_dict`` for checkpoints."""

    def __init__(self, cfg: TrainConfig, spec: KinematicSpec, expert: ExpertArrays) -> None:
        self.cfg, self.spec, self.expert = cfg, spec, expert
        self.model = model_spec(cfg.model)
        torch.manual_seed(cfg.seed)
        self.nets = build_nets(cfg, spec, expert)
        groups = {"pe": (self.model.joint_params, cfg.lr), "v": (("value",), cfg.value_lr),
                  "d": (("disc",), cfg.disc_lr), "bc": (self.model.bc_params, cfg.bc_lr)}
        self.params: dict[str, list[torch.nn.Parameter]] = {}
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        for name in OPTIMIZERS[self.model.trainer]:
            names, lr = groups[name]
            self.params[name] = _params(self.nets, names)
            self.optimizers[name] = torch.optim.Adam(self._groups(name, names, lr), lr=lr, fused=True)
        self.disc_objective = make_disc_objective(cfg)
        self.rng = np.random.default_rng([cfg.seed, 7])
        self.sampler = ExpertSampler(expert, self.rng, cfg.window_weighting, cfg.episode_code)
        self.gen = torch.Generator().manual_seed(cfg.seed + 11)
        self.version = 0            # policy version = number of updates applied
        self.skipped_steps = 0      # gradient steps refused for a non-finite loss or gradient
        self.expert_states = torch.from_numpy(expert.states)
        self.expert_actions = torch.from_numpy(expert.actions)
        self.average = WeightAverage(self.nets, decay=cfg.average_decay) if cfg.average_decay > 0 else None

    def _groups(self, name: str, names: Sequence[str], lr: float) -> list:
        """The parameter groups of optimizer ``name``: one, but for ``pe`` with ``encoder_lr`` > 0,
        where the networks besides the policy take a group of their own at that step size."""
        if name != "pe" or self.cfg.encoder_lr == 0 or "policy" not in names or set(names) == {"policy"}:
            return [{"params": self.params[name]}]
        policy = _params(self.nets, ("policy",))
        mine = {id(p) for p in policy}
        return [{"params": policy, "lr": lr},
                {"params": [p for p in self.params[name] if id(p) not in mine], "lr": self.cfg.encoder_lr}]

    @property
    def beta(self) -> float:
        return self.disc_objective.beta_value

    def actor_weights(self) -> dict[str, np.ndarray]:
        return self.nets.actor_weights()

    def code_windows(self, idx: np.ndarray) -> torch.Tensor:
        """The encoder's input for the codes of expert windows ``idx`` (see
        :meth:`ExpertSampler.code_features`)."""
        return torch.from_numpy(self.sampler.code_features(idx))

    def advance_version(self) -> None:
        """One update applied: the policy version counts it and the weight average takes it in."""
        self.version += 1
        if self.average is not None:
            self.average.update()

    def state_dict(self) -> dict:
        return {
            "nets": self.nets.state_dict(),
            **{f"opt_{name}": opt.state_dict() for name, opt in self.optimizers.items()},
            **({"average": self.average.state_dict()} if self.average is not None else {}),
            "beta": self.beta,
            "version": self.version,
            "numpy_rng": json.dumps(self.rng.bit_generator.state),
            "torch_gen": self.gen.get_state(),
            "torch_global": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.nets.load_state_dict(state["nets"])
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[f"opt_{name}"])
        if self.average is not None:
            if "average" in state:
                self.average.load_state_dict(state["average"])
            else:   # a checkpoint written without the average: it starts from the loaded weights
                self.average = WeightAverage(self.nets, decay=self.cfg.average_decay)
        self.disc_objective.set_beta(float(state["beta"]))
        self.version = int(state["version"])
        self.rng.bit_generator.state = json.loads(state["numpy_rng"])
        self.gen.set_state(state["torch_gen"])
        torch.set_rng_state(state["torch_global"])
