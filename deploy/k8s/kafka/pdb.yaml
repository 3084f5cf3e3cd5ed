# VARIANT (see deployment.yaml): one replica away at a time; Kafka moves its
# partitions to the others meanwhile.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: motiond-kafka
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: kafka-replica
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: motiond
      app.kubernetes.io/component: kafka-replica
