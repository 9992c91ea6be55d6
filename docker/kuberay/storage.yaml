# The volume every Ray pod mounts at /shared: Ray Train/Tune storage (--storage /shared/ray),
# checkpoints and sweep state. All pods write to it at once, so it must be ReadWriteMany
# (NFS, CephFS, Filestore, EFS, Azure Files, ...). With S3 storage (--storage s3://bucket/ray)
# this PVC is optional.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: occprophet-shared
spec:
  accessModes: [ReadWriteMany]
  # storageClassName: <an RWX-capable class>   # the default class is often ReadWriteOnce only
  resources:
    requests:
      storage: 500Gi
