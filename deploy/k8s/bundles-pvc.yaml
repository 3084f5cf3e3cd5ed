# The model bundles (motiond train writes one directory each), read by every
# pod. Fill it once (a job or `kubectl cp` into a pod that mounts it writable)
# with a directory `current` (a bundle, or a symlink to one): the pods mount it
# read-only at /bundles (model = "/bundles/current"). ReadOnlyMany needs a storage class that offers it (NFS,
# CephFS, most cloud file stores).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: motiond-bundles
  labels:
    app.kubernetes.io/name: motiond
spec:
  accessModes:
    - ReadOnlyMany
  resources:
    requests:
      storage: 1Gi
