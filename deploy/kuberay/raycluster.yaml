# KubeRay RayCluster for mmgail. Build an image with the project installed
# (`pip install torch==2.13.0 && pip install .`) and set it below.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: mmgail
  labels:
    app: mmgail
spec:
  rayVersion: "2.61.0"
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"   # the pod network only (KubeRay's operator submits jobs through it);
                                  # the head Service stays ClusterIP: reach it with kubectl port-forward
      metrics-export-port: "8080"
    template:
      metadata:
        labels:
          app: mmgail
          role: learner
        annotations:
          prometheus.io/scrape: "true"
          prometheus.io/port: "9400"
      spec:
        containers:
          - name: ray-head
            image: mmgail:latest
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
              - {containerPort: 9400, name: mmgail-metrics}
              - {containerPort: 8080, name: ray-metrics}
            resources:
              limits: {cpu: "4", memory: 8Gi}
              requests: {cpu: "2", memory: 4Gi}
  workerGroupSpecs:
    - groupName: actors
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        metrics-export-port: "8080"
      template:
        spec:
          containers:
            - name: ray-worker
              image: mmgail:latest
              ports:
                - {containerPort: 8080, name: ray-metrics}
              resources:
                limits: {cpu: "2", memory: 4Gi}
                requests: {cpu: "2", memory: 2Gi}
