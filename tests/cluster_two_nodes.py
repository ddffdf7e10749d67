"""Helper script (run by tests/test_ray_cluster.py in a fresh process): a two-node Ray cluster on
127.0.0.1 (head + one worker node, one CPU each), then cluster-mode training attached to it."""
import json
import sys
import tempfile

from learner.runtime.ray_service import prepare_local_ray_env

prepare_local_ray_env()
from ray.cluster_utils import Cluster  # noqa: E402

from common.config import TrainConfig  # noqa: E402
from learner.runtime.ray_service import train_ray  # noqa: E402

cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
cluster.add_node(num_cpus=1)
cluster.wait_for_nodes()
try:
    cfg = TrainConfig(runtime="ray", demos_per_mode=16, actors=8, horizon=32, minibatch=64, disc_minibatch=64,
                      iterations=3, metrics_port=-1, checkpoint_every=100, log_every=1,
                      allow_unauthenticated_ray=True)   # a loopback test cluster without Ray's token auth
    with tempfile.TemporaryDirectory() as tmp:
        m = train_ray(cfg, tmp + "/run", address=cluster.address, log=lambda s: print(s, file=sys.stderr))
    print(json.dumps({"iteration": m["iteration"], "nodes": m["actors/nodes"]}))
finally:
    import ray
    ray.shutdown()
    cluster.shutdown()
