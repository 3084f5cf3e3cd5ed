# A shard's streams stop while it is away: drain nodes one shard at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: motiond
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: shard
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: motiond
      app.kubernetes.io/component: shard
