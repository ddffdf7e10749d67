# Prometheus alert rules for an mmgail learner (loaded by deploy/prometheus.yml).
# Each rule names what went wrong; docs/internals.md ("Watching a run") says what to do.
groups:
  - name: mmgail
    rules:
      - alert: MmgailLearnerDown
        expr: up{job="mmgail-learner"} == 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "the learner's /metrics has not answered for 2 minutes (stopped, crashed or unreachable)"
      - alert: MmgailNoProgress
        expr: up{job="mmgail-learner"} == 1 and increase(mmgail_iterations_total[10m]) == 0
        for: 5m
        labels: {severity: page}
        annotations:
          summary: "no update for 10 minutes although the learner is up (no rollouts arrive, or it is stuck)"
      - alert: MmgailSkippedGradientSteps
        expr: increase(mmgail_skipped_gradient_steps_total[10m]) > 0
        labels: {severity: warn}
        annotations:
          summary: "gradient steps refused for a non-finite loss or gradient in the last 10 minutes"
      - alert: MmgailMessagesRejected
        expr: sum(rate(mmgail_rejected_messages_total[5m])) > 1
        for: 5m
        labels: {severity: warn}
        annotations:
          summary: "more than one rollout message a second is being dropped (see the reason label)"
      - alert: MmgailActorsRestarting
        expr: sum(increase(mmgail_actor_restarts_total[15m])) > 5
        labels: {severity: warn}
        annotations:
          summary: "more than 5 actor failures in 15 minutes"
      - alert: MmgailNoActors
        expr: mmgail_actors_alive == 0
        for: 2m
        labels: {severity: page}
        annotations:
          summary: "no rollout actor is alive"
      - alert: MmgailCheckpointStale
        expr: time() - mmgail_last_checkpoint_timestamp_seconds > 1800
        labels: {severity: warn}
        annotations:
          summary: "no checkpoint written for 30 minutes"
