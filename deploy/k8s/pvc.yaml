# Checkpoints, shared read-only by every replica. Fill it once (a Job, or a copy into a volume
# made from a snapshot); ReadOnlyMany needs a storage class that offers it (NFS, CephFS, most
# cloud file stores; a block volume cloned per pod from a snapshot works too).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: a4a-models
  labels:
    app.kubernetes.io/name: a4a
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 20Gi
