"""Running a training: the run loop, the run directory session, checkpoints, Prometheus
telemetry, and the runtimes that feed the loop (inline, Ray actors over ZeroMQ, offline BC)."""
