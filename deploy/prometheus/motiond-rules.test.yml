# promtool test rules deploy/prometheus/motiond-rules.test.yml
rule_files:
  - motiond-rules.yml
evaluation_interval: 30s
tests:
  # A daemon that stops answering; another that keeps answering.
  - interval: 1m
    input_series:
      - series: 'up{job="motiond", instance="a:9108"}'
        values: '1 1 0 0 0'
      - series: 'up{job="motiond", instance="b:9108"}'
        values: '1 1 1 1 1'
    alert_rule_test:
      - eval_time: 2m
        alertname: MotiondDown
      - eval_time: 4m
        alertname: MotiondDown
        exp_alerts:
          - exp_labels: {severity: critical, job: motiond, instance: "a:9108"}
            exp_annotations:
              summary: "motiond a:9108 does not answer /metrics"
              description: "The scrape of a:9108 failed for a minute: the daemon is down, restarting or unreachable. Its streams are not classified."

  # Frames stop at 10m; the streams are forgotten a minute later (ttl). b never
  # had a stream: silence there is no alert.
  - interval: 1m
    input_series:
      - series: 'motiond_frames_received_total{job="motiond", instance="a:9108"}'
        values: '0+1200x10 12000x20'
      - series: 'motiond_active_streams{job="motiond", instance="a:9108"}'
        values: '10x10 0x20'
      - series: 'motiond_frames_received_total{job="motiond", instance="b:9108"}'
        values: '0x30'
      - series: 'motiond_active_streams{job="motiond", instance="b:9108"}'
        values: '0x30'
    alert_rule_test:
      - eval_time: 12m
        alertname: MotiondNoFrames
      - eval_time: 16m
        alertname: MotiondNoFrames
        exp_alerts:
          - exp_labels: {severity: warning, job: motiond, instance: "a:9108"}
            exp_annotations:
              summary: "motiond a:9108 received no frames for 5 minutes"
              description: "a:9108 held streams in the last 15 minutes but received no frame in the last 5. Check the producers, their endpoints and motiond_curve_handshake_failures_total."
      # 15 minutes after the last stream was held the producers count as gone.
      - eval_time: 27m
        alertname: MotiondNoFrames

  # 5 % of a's messages are rejected, 0.5 % of b's.
  - interval: 1m
    input_series:
      - series: 'motiond_messages_received_total{job="motiond", instance="a:9108"}'
        values: '0+6000x30'
      - series: 'motiond_messages_rejected_total{job="motiond", instance="a:9108", reason="wrong_size"}'
        values: '0+300x30'
      - series: 'motiond_messages_rejected_total{job="motiond", instance="a:9108", reason="undecodable"}'
        values: '0x30'
      - series: 'motiond_messages_received_total{job="motiond", instance="b:9108"}'
        values: '0+6000x30'
      - series: 'motiond_messages_rejected_total{job="motiond", instance="b:9108", reason="wrong_size"}'
        values: '0+30x30'
    promql_expr_test:
      - expr: instance:motiond_messages_rejected:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'instance:motiond_messages_rejected:ratio_rate5m{job="motiond", instance="a:9108"}'
            value: 0.05
          - labels: 'instance:motiond_messages_rejected:ratio_rate5m{job="motiond", instance="b:9108"}'
            value: 0.005
      - expr: reason:motiond_messages_rejected:rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'reason:motiond_messages_rejected:rate5m{job="motiond", reason="wrong_size"}'
            value: 5.5
          - labels: 'reason:motiond_messages_rejected:rate5m{job="motiond", reason="undecodable"}'
            value: 0
    alert_rule_test:
      - eval_time: 8m
        alertname: MotiondRejectingMessages
      - eval_time: 20m
        alertname: MotiondRejectingMessages
        exp_alerts:
          - exp_labels: {severity: warning, job: motiond, instance: "a:9108"}
            exp_annotations:
              summary: "motiond a:9108 rejects 5% of its input"
              description: "More than 1 % of ingest messages were rejected for 10 minutes. The reasons are in motiond_messages_rejected_total{reason}, each message's on the error/<stream>/ topic."

  # a's predictions take 100-250 ms, b's 5-10 ms.
  - interval: 1m
    input_series:
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="a:9108", le="0.01"}'
        values: '0x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="a:9108", le="0.1"}'
        values: '0x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="a:9108", le="0.25"}'
        values: '0+600x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="a:9108", le="+Inf"}'
        values: '0+600x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="b:9108", le="0.005"}'
        values: '0x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="b:9108", le="0.01"}'
        values: '0+600x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="b:9108", le="0.1"}'
        values: '0+600x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="b:9108", le="0.25"}'
        values: '0+600x20'
      - series: 'motiond_end_to_end_latency_seconds_bucket{job="motiond", instance="b:9108", le="+Inf"}'
        values: '0+600x20'
    promql_expr_test:
      - expr: instance:motiond_end_to_end_latency_seconds:p99_5m
        eval_time: 10m
        exp_samples:
          - labels: 'instance:motiond_end_to_end_latency_seconds:p99_5m{job="motiond", instance="a:9108"}'
            value: 0.2485
          - labels: 'instance:motiond_end_to_end_latency_seconds:p99_5m{job="motiond", instance="b:9108"}'
            value: 0.00995
    alert_rule_test:
      - eval_time: 4m
        alertname: MotiondLatencyHigh
      - eval_time: 12m
        alertname: MotiondLatencyHigh
        exp_alerts:
          - exp_labels: {severity: warning, job: motiond, instance: "a:9108"}
            exp_annotations:
              summary: "motiond a:9108 p99 latency 248.5ms"
              description: "The 99th percentile from receiving a window's last message to publishing its prediction is over 100 ms: the daemon is near its capacity. Add a shard, or send more frames per message."

  # A failed reload at 5m, then a good one at 30m.
  - interval: 1m
    input_series:
      - series: 'motiond_reloads_total{job="motiond", instance="a:9108", result="failed"}'
        values: '0x4 1x40'
      - series: 'motiond_reloads_total{job="motiond", instance="a:9108", result="ok"}'
        values: '0x29 1x15'
    alert_rule_test:
      - eval_time: 4m
        alertname: MotiondReloadFailed
      - eval_time: 6m
        alertname: MotiondReloadFailed
        exp_alerts:
          - exp_labels: {severity: warning, job: motiond, instance: "a:9108", result: failed}
            exp_annotations:
              summary: "motiond a:9108 kept its old model: a reload failed"
              description: "A SIGHUP reload failed (the log line with \"event\": \"reload_failed\" says why); the daemon serves the model it had. Fix the bundle and reload again."
      - eval_time: 25m
        alertname: MotiondReloadFailed

  # A producer's PUB drops messages: 3 gaps a minute from 10m.
  - interval: 1m
    input_series:
      - series: 'motiond_stream_gaps_total{job="motiond", instance="a:9108"}'
        values: '0x10 3+3x20'
    alert_rule_test:
      - eval_time: 10m
        alertname: MotiondIngestGaps
      - eval_time: 20m
        alertname: MotiondIngestGaps
        exp_alerts:
          - exp_labels: {severity: warning, job: motiond, instance: "a:9108"}
            exp_annotations:
              summary: "motiond a:9108: 30 stream gaps in 10 minutes"
              description: "Streams' seq jumped: messages were dropped before the daemon, by a producer's PUB socket (the daemon did not keep up, or the network) or by the producer. Each gap restarts that stream's window."
