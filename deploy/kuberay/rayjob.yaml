# KubeRay RayJob: runs one mmgail training on its own RayCluster and tears it down after.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: mmgail-circle
spec:
  entrypoint: >-
    mmgail train --runtime ray --address auto --env circle --out /tmp/runs/circle
    --set bind_address=0.0.0.0 --set metrics_address=0.0.0.0 --metrics-port 9400
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"   # the pod network only (the operator submits the job through it);
                                    # the head Service stays ClusterIP: reach it with kubectl port-forward
      template:
        spec:
          containers:
            - name: ray-head
              image: mmgail:latest
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 9400, name: mmgail-metrics}
              resources:
                limits: {cpu: "4", memory: 8Gi}
    workerGroupSpecs:
      - groupName: actors
        replicas: 2
        rayStartParams: {}
        template:
          spec:
            containers:
              - name: ray-worker
                image: mmgail:latest
                resources:
                  limits: {cpu: "2", memory: 4Gi}
