# A long-lived, autoscaling OccProphet RayCluster (KubeRay >= v1.5.1 for authOptions).
#   kubectl apply -f docker/kuberay/storage.yaml -f docker/kuberay/raycluster.yaml
# The image is docker/Dockerfile pushed to your registry; keep its Ray version equal to rayVersion.
# MLFLOW_TRACKING_URI expects a Service named `mlflow` in this namespace (see docker/README.md).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: occprophet
spec:
  rayVersion: "2.60.0"
  # KubeRay generates a token Secret and sets RAY_AUTH_MODE/RAY_AUTH_TOKEN on every Ray container.
  authOptions:
    mode: token
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300   # GPU pods are slow to come back; don't drop them between trials
    resources:
      limits: {cpu: "500m", memory: "512Mi"}
      requests: {cpu: "500m", memory: "512Mi"}
  headGroupSpec:
    # rayStartParams values must be strings (map[string]string in the CRD).
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"   # the head only runs drivers (job entrypoint, Tune); trials go to workers
      num-gpus: "0"
      disable-usage-stats: "true"
    template:
      spec:
        securityContext:
          fsGroup: 100   # group `users` of the image's `ray` user: makes the PVC writable
        containers:
          - name: ray-head
            image: registry.example.com/occprophet:ray2.60.0-py311-cu128
            env:
              - name: MLFLOW_TRACKING_URI
                value: http://mlflow:5000
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              limits: {cpu: "4", memory: "16Gi"}
              requests: {cpu: "4", memory: "16Gi"}
            volumeMounts:
              - {name: shared, mountPath: /shared}
              - {name: dshm, mountPath: /dev/shm}
        volumes:
          - name: shared
            persistentVolumeClaim:
              claimName: occprophet-shared
          - name: dshm
            emptyDir: {medium: Memory, sizeLimit: 4Gi}
  workerGroupSpecs:
    - groupName: gpu-workers
      replicas: 2
      minReplicas: 0
      maxReplicas: 8
      rayStartParams: {}   # num-gpus / num-cpus come from the container limits
      template:
        spec:
          securityContext:
            fsGroup: 100
          # Many GPU node pools are tainted; add the matching tolerations / nodeSelector here.
          containers:
            - name: ray-worker
              image: registry.example.com/occprophet:ray2.60.0-py311-cu128
              env:
                - name: MLFLOW_TRACKING_URI
                  value: http://mlflow:5000
              resources:
                limits: {cpu: "8", memory: "48Gi", nvidia.com/gpu: 1}
                requests: {cpu: "8", memory: "48Gi", nvidia.com/gpu: 1}
              volumeMounts:
                - {name: shared, mountPath: /shared}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: shared
              persistentVolumeClaim:
                claimName: occprophet-shared
            # Ray's object store and the DataLoader workers use /dev/shm; the container
            # default (64 MB) makes Ray fall back to /tmp. ~30% of the pod's memory.
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 16Gi
