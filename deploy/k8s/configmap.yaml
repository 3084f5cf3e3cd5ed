# Settings of the shards (docs/configuration.md), mounted over the image's
# /etc/motiond/motiond.toml. shard_index comes from each pod's ordinal
# (statefulset.yaml); shard_count must equal the StatefulSet's replicas.
apiVersion: v1
kind: ConfigMap
metadata:
  name: motiond-config
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: shard
data:
  motiond.toml: |
    # The bundle volume (bundles-pvc.yaml) is mounted read-only at /bundles.
    model = "/bundles/current"
    ingest_bind = "tcp://*:5555"
    publish_bind = "tcp://*:5556"
    http_bind = "0.0.0.0:9108"

    # Keep equal to spec.replicas of statefulset.yaml.
    shard_count = 2

    # Capacity of one shard: the memory request of statefulset.yaml is sized for it.
    max_streams = 2000
    stream_ttl_seconds = 60.0
    max_message_bytes = 1048576
    max_frames_per_message = 256
    batch_max_frames = 4096
    rcvhwm = 10000
    sndhwm = 10000
    intra_op_threads = 1
    status_interval_seconds = 5.0

    # terminationGracePeriodSeconds (20 s) stays above drain + linger.
    drain_seconds = 5.0
    linger_ms = 1000

    log_level = "info"
    log_format = "json"
