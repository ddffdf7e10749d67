"""Prometheus metrics of the learner (prefix ``mmgail_``, base units, ``_total`` on counters).

The names here are a public contract: the Grafana dashboard and the alert rules in ``deploy/``
(``deploy/alerts.yml``) refer to them, and tests check that every name they use is in :data:`METRIC_NAMES`.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, start_http_server
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector


class OptionalGauge(Collector):
    """A gauge that has no sample until it is first set, so "not measured yet" is not a 0 that
    looks like a result (for evaluation scores, the last checkpoint time, the policy lag)."""

    def __init__(self, name: str, documentation: str, *, registry: CollectorRegistry) -> None:
        self.name, self.documentation = name, documentation
        self.value: float | None = None
        registry.register(self)

    def set(self, value: float) -> None:
        self.value = float(value)

    def collect(self):
        family = GaugeMetricFamily(self.name, self.documentation)
        if self.value is not None:
            family.add_metric([], self.value)
        yield family

    def describe(self):
        yield GaugeMetricFamily(self.name, self.documentation)

LOSS_TERMS = ("ppo", "value", "entropy", "cvae_nll", "cvae_kl", "contrastive", "mmd", "corrective_nll", "total",
              "discriminator")


class Telemetry:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        r = self.registry = registry or CollectorRegistry()
        self.env_steps = Counter("mmgail_env_steps_total", "Environment steps received by the learner", registry=r)
        self.trajectories = Counter("mmgail_trajectories_total", "Rollout messages accepted", registry=r)
        self.rejected = Counter("mmgail_rejected_messages_total", "Messages dropped, by reason", ["reason"],
                                registry=r)
        self.iterations = Counter("mmgail_iterations_total", "Learner updates applied", registry=r)
        self.actor_restarts = Counter("mmgail_actor_restarts_total", "Rollout actors restarted or replaced",
                                      ["actor"], registry=r)
        self.policy_version = Gauge("mmgail_policy_version", "Current policy version", registry=r)
        self.policy_lag = OptionalGauge("mmgail_policy_lag_versions", "Mean policy lag of the last batch (versions)",
                                        registry=r)
        self.loss = Gauge("mmgail_loss", "Loss terms of the last update", ["term"], registry=r)
        self.disc_acc = Gauge("mmgail_discriminator_accuracy_ratio", "Discriminator accuracy", ["side"], registry=r)
        self.vail_beta = Gauge("mmgail_vail_beta", "VAIL Lagrange multiplier beta", registry=r)
        self.vail_kl = Gauge("mmgail_vail_kl", "Mean KL of the VAIL bottleneck", registry=r)
        self.reward = Gauge("mmgail_reward_mean", "Mean discriminator reward of the last batch", registry=r)
        self.update_seconds = Gauge("mmgail_update_seconds", "Duration of the last learner update", registry=r)
        self.steps_per_second = Gauge("mmgail_env_steps_per_second", "End-to-end env steps per second", registry=r)
        self.actors_alive = Gauge("mmgail_actors_alive", "Rollout actors alive", registry=r)
        self.last_checkpoint = OptionalGauge("mmgail_last_checkpoint_timestamp_seconds",
                                             "Unix time of the last checkpoint written", registry=r)
        self.skipped_steps = Counter("mmgail_skipped_gradient_steps_total",
                                     "Gradient steps refused for a non-finite loss or gradient (alarm if it grows)",
                                     registry=r)
        self.eval_r_mse = OptionalGauge("mmgail_eval_r_mse", "Latest evaluation R-MSE (normalized)", registry=r)
        self.eval_s_mse = OptionalGauge("mmgail_eval_s_mse", "Latest evaluation S-MSE (normalized)", registry=r)
        self.eval_precision = OptionalGauge("mmgail_eval_precision_ratio", "Latest evaluation precision (share of "
                                            "prior samples near a held-out demonstration)", registry=r)
        self.eval_posterior_mmd2 = OptionalGauge("mmgail_eval_posterior_mmd2", "Latest evaluation MMD^2 between "
                                                 "the codes of held-out windows and N(0, I)", registry=r)
        self._server = None

    def serve(self, port: int, addr: str = "127.0.0.1"):
        """Start the /metrics HTTP endpoint; port 0 picks a free one. Returns the bound port."""
        self._server, thread = start_http_server(port, addr=addr, registry=self.registry)
        return self._server.server_address[1]

    def close(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None

    def record_update(self, m: dict) -> None:
        self.iterations.inc()
        if m.get("learner/skipped_steps"):
            self.skipped_steps.inc(m["learner/skipped_steps"])
        self.policy_version.set(m.get("policy/version", 0))
        for term in LOSS_TERMS:
            key = "disc/loss" if term == "discriminator" else f"loss/{term}"
            if key in m:
                self.loss.labels(term=term).set(m[key])
        for side in ("expert", "policy"):
            if f"disc/acc_{side}" in m:
                self.disc_acc.labels(side=side).set(m[f"disc/acc_{side}"])
        self.vail_beta.set(m.get("disc/vail_beta", 0.0))
        self.vail_kl.set(m.get("disc/vail_kl", 0.0))
        self.reward.set(m.get("reward/mean", 0.0))
        self.update_seconds.set(m.get("time/update_s", 0.0))
        if "throughput/steps_per_s" in m:
            self.steps_per_second.set(m["throughput/steps_per_s"])
        if "policy/lag" in m:
            self.policy_lag.set(m["policy/lag"])
        if m.get("eval/r_mse") is not None:
            self.eval_r_mse.set(m["eval/r_mse"])
        if m.get("eval/s_mse") is not None:
            self.eval_s_mse.set(m["eval/s_mse"])
        if m.get("eval/precision") is not None:
            self.eval_precision.set(m["eval/precision"])
        if m.get("eval/posterior_mmd2") is not None:
            self.eval_posterior_mmd2.set(m["eval/posterior_mmd2"])


METRIC_NAMES = (
    "mmgail_env_steps_total", "mmgail_trajectories_total", "mmgail_rejected_messages_total",
    "mmgail_iterations_total", "mmgail_actor_restarts_total", "mmgail_policy_version",
    "mmgail_policy_lag_versions", "mmgail_loss", "mmgail_discriminator_accuracy_ratio", "mmgail_vail_beta",
    "mmgail_vail_kl", "mmgail_reward_mean", "mmgail_update_seconds", "mmgail_env_steps_per_second",
    "mmgail_actors_alive", "mmgail_last_checkpoint_timestamp_seconds", "mmgail_eval_r_mse", "mmgail_eval_s_mse",
    "mmgail_eval_precision_ratio", "mmgail_eval_posterior_mmd2", "mmgail_skipped_gradient_steps_total",
)
