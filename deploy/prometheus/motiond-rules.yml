# Recording and alert rules of motiond (deploy/README.md, "Prometheus").
#
#   promtool check rules deploy/prometheus/motiond-rules.yml
#   promtool test rules deploy/prometheus/motiond-rules.test.yml
#
# They assume the scrape job is named `motiond` (prometheus.yml here) and that
# each daemon is one `instance`. Every metric is in docs/metrics.md.
groups:
  - name: motiond-recording
    interval: 30s
    rules:
      - record: instance:motiond_frames_received:rate1m
        expr: sum by (job, instance) (rate(motiond_frames_received_total[1m]))
      - record: instance:motiond_messages_received:rate5m
        expr: sum by (job, instance) (rate(motiond_messages_received_total[5m]))
      - record: instance:motiond_messages_rejected:rate5m
        expr: sum by (job, instance) (rate(motiond_messages_rejected_total[5m]))
      # Share of ingest messages rejected (NaN while nothing is received).
      - record: instance:motiond_messages_rejected:ratio_rate5m
        expr: |
          instance:motiond_messages_rejected:rate5m
            / instance:motiond_messages_received:rate5m
      - record: reason:motiond_messages_rejected:rate5m
        expr: sum by (job, reason) (rate(motiond_messages_rejected_total[5m]))
      - record: label:motiond_predictions:rate5m
        expr: sum by (job, label) (rate(motiond_predictions_total[5m]))
      - record: instance:motiond_end_to_end_latency_seconds:p50_5m
        expr: |
          histogram_quantile(0.5,
            sum by (job, instance, le) (rate(motiond_end_to_end_latency_seconds_bucket[5m])))
      - record: instance:motiond_end_to_end_latency_seconds:p99_5m
        expr: |
          histogram_quantile(0.99,
            sum by (job, instance, le) (rate(motiond_end_to_end_latency_seconds_bucket[5m])))
      - record: job:motiond_end_to_end_latency_seconds:p99_5m
        expr: |
          histogram_quantile(0.99,
            sum by (job, le) (rate(motiond_end_to_end_latency_seconds_bucket[5m])))
      - record: job:motiond_active_streams:sum
        expr: sum by (job) (motiond_active_streams)

  - name: motiond-alerts
    rules:
      - alert: MotiondDown
        expr: up{job="motiond"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "motiond {{ $labels.instance }} does not answer /metrics"
          description: >-
            The scrape of {{ $labels.instance }} failed for a minute: the daemon is
            down, restarting or unreachable. Its streams are not classified.

      - alert: MotiondNoFrames
        # No frames for 5 minutes on a daemon that held streams in the last 15:
        # the producers lost their way (network, routing, CURVE keys). Held
        # streams are forgotten after stream_ttl_seconds (60 s), hence the window.
        expr: |
          sum by (job, instance) (increase(motiond_frames_received_total[5m])) == 0
          and on (job, instance)
          max by (job, instance) (max_over_time(motiond_active_streams[15m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} received no frames for 5 minutes"
          description: >-
            {{ $labels.instance }} held streams in the last 15 minutes but received no
            frame in the last 5. Check the producers, their endpoints and
            motiond_curve_handshake_failures_total.

      - alert: MotiondRejectingMessages
        expr: instance:motiond_messages_rejected:ratio_rate5m > 0.01
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} rejects {{ $value | humanizePercentage }} of its input"
          description: >-
            More than 1 % of ingest messages were rejected for 10 minutes. The reasons
            are in motiond_messages_rejected_total{reason}, each message's on the
            error/<stream>/ topic.

      - alert: MotiondLatencyHigh
        # The budget: 100 ms at the 99th percentile (docs/performance.md measures 3-9 ms
        # below 70 % of a daemon's capacity; beyond it the queue wait dominates).
        expr: instance:motiond_end_to_end_latency_seconds:p99_5m > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} p99 latency {{ $value | humanizeDuration }}"
          description: >-
            The 99th percentile from receiving a window's last message to publishing
            its prediction is over 100 ms: the daemon is near its capacity. Add a
            shard, or send more frames per message.

      - alert: MotiondReloadFailed
        expr: increase(motiond_reloads_total{result="failed"}[15m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} kept its old model: a reload failed"
          description: >-
            A SIGHUP reload failed (the log line with "event": "reload_failed" says why);
            the daemon serves the model it had. Fix the bundle and reload again.

      - alert: MotiondIngestGaps
        # Frames lost before the daemon: under ingest_connect a producer's PUB drops
        # what the daemon's SUB does not take in time (past its sndhwm), and each
        # gap restarts that stream's windows.
        expr: sum by (job, instance) (increase(motiond_stream_gaps_total[10m])) > 10
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }}: {{ $value }} stream gaps in 10 minutes"
          description: >-
            Streams' seq jumped: messages were dropped before the daemon, by a
            producer's PUB socket (the daemon did not keep up, or the network) or by
            the producer. Each gap restarts that stream's window.

      - alert: MotiondInternalErrors
        expr: sum by (job, instance) (increase(motiond_internal_errors_total[10m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} caught unexpected exceptions"
          description: >-
            A bug: the daemon survived it and dropped the message or batch. The log
            has the traceback ("event": "internal_error").

      - alert: MotiondStreamsFull
        expr: sum by (job, instance) (increase(motiond_streams_refused_total[10m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "motiond {{ $labels.instance }} refuses new streams at max_streams"
          description: >-
            max_streams streams are held: raise it (and the memory limit) or add a shard.

      - alert: MotiondRefusedClient
        expr: sum by (job, instance) (increase(motiond_curve_handshake_failures_total{kind="auth"}[10m])) > 0
        labels:
          severity: info
        annotations:
          summary: "motiond {{ $labels.instance }} refused a CURVE client key"
          description: >-
            A client whose public key is not in curve_allow_dir tried to connect
            (docs/security.md).
