# VARIANT (see deployment.yaml): the settings of the Kafka replicas. As the
# shards' (../configmap.yaml) without shard_count: Kafka partitions the streams.
apiVersion: v1
kind: ConfigMap
metadata:
  name: motiond-kafka-config
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: kafka-replica
data:
  motiond.toml: |
    model = "/bundles/current"
    publish_bind = "tcp://*:5556"
    http_bind = "0.0.0.0:9108"
    max_streams = 2000
    stream_ttl_seconds = 60.0
    max_message_bytes = 1048576
    max_frames_per_message = 256
    batch_max_frames = 4096
    sndhwm = 10000
    intra_op_threads = 1
    status_interval_seconds = 5.0
    drain_seconds = 5.0
    linger_ms = 1000
    log_level = "info"
    log_format = "json"
