# Ray cluster launcher config for `ray up deploy/ray-cluster.yaml` (on-premise / SSH nodes).
# Fill in the host names, then:
#   ray up deploy/ray-cluster.yaml
#   ray dashboard deploy/ray-cluster.yaml &      # the dashboard listens on the head's loopback only: SSH tunnel
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- mmgail train --runtime ray --address auto --set bind_address=0.0.0.0 --out /tmp/runs/circle
# Cluster mode encrypts and authenticates the trajectory stream (CURVE, one key per actor) and
# refuses to run with Ray's token authentication disabled (see README, "On a cluster").
# The learner runs on the head node; its trajectory socket binds to `bind_address` and its
# Prometheus endpoint listens on port 9400 (see deploy/prometheus.yml).
cluster_name: mmgail
provider:
  type: local
  head_ip: HEAD_HOST_OR_IP
  worker_ips: [WORKER_1, WORKER_2]
auth:
  ssh_user: ubuntu
min_workers: 2
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 30
file_mounts:
  "/opt/mmgail": "."
setup_commands:
  - cd /opt/mmgail && MMGAIL_EXTRAS= bash deploy/install.sh
  - /opt/mmgail/.venv/bin/pip install 'ray[default]'   # the dashboard / job server for `ray job submit`
  - echo 'export PATH=/opt/mmgail/.venv/bin:$PATH' >> ~/.bashrc
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=127.0.0.1 --metrics-export-port=8080 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --metrics-export-port=8080
