# The component ablation sweep (tune_spaces/components.yaml) as a RayJob: KubeRay creates the
# cluster below, submits the entrypoint from a Kubernetes Job, and deletes the cluster after.
#   kubectl apply -f docker/kuberay/storage.yaml -f docker/kuberay/rayjob.yaml
#   kubectl logs -f job/occprophet-components
# To run on the long-lived cluster of raycluster.yaml instead, replace rayClusterSpec with
#   clusterSelector: {ray.io/cluster: occprophet}
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: occprophet-components
spec:
  # Relative paths resolve in the image's working directory (/home/ray/occprophet), where the
  # Dockerfile puts jobs/ and tune_spaces/. S3 instead of the PVC: --storage s3://bucket/ray
  # (credentials from the pod's service account or AWS_* env vars).
  entrypoint: >-
    python jobs/sweep.py tune_spaces/components.yaml --storage /shared/ray
    --mlflow-uri http://mlflow:5000 --workers 2 --gpus-per-worker 1
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600   # keep the finished cluster an hour for logs
  # env_vars only: every dependency is baked into the image (a `pip:` list would install per job
  # and needs registry access from the pods).
  runtimeEnvYAML: |
    env_vars:
      MLFLOW_TRACKING_URI: "http://mlflow:5000"
      PYTHONUNBUFFERED: "1"
  rayClusterSpec:
    rayVersion: "2.60.0"
    authOptions:
      mode: token
    enableInTreeAutoscaling: true
    autoscalerOptions:
      upscalingMode: Default
      idleTimeoutSeconds: 300
      resources:
        limits: {cpu: "500m", memory: "512Mi"}
        requests: {cpu: "500m", memory: "512Mi"}
    headGroupSpec:
      rayStartParams:   # values must be strings
        dashboard-host: "0.0.0.0"
        num-cpus: "0"   # drivers only; trials go to the GPU workers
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
      # Each trial takes --workers 2 x --gpus-per-worker 1; the autoscaler adds pods for
      # concurrent trials up to maxReplicas.
      - groupName: gpu-workers
        replicas: 2
        minReplicas: 0
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            securityContext:
              fsGroup: 100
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
              - name: dshm   # ~30% of the pod's memory for the object store
                emptyDir: {medium: Memory, sizeLimit: 16Gi}
