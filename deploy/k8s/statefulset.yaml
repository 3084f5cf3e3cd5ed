# The shards: N daemons, stream id -> shard crc32(id) mod N (docs/protocol.md,
# "Several daemons"). A StatefulSet, since each pod's ordinal is its shard_index
# and producers address each shard by its stable name (service.yaml).
#
# Resources, from docs/performance.md ("Daemon: throughput, latency, memory"):
# a daemon uses one core and takes 80,000-105,000 frames/s in single-frame
# messages, 170,000-195,000 in 32-frame messages (size for at most 70 % of
# that: above it a daemon queues); memory is 80-120 KiB per stream held at
# 120 Hz on top of about 80 MiB of an idle daemon. For max_streams = 2000
# (configmap.yaml): 80 MiB + 2000 x 120 KiB = 315 MiB, requested with room for
# the bundle, batches and queued messages as 512 MiB; the limit leaves as much
# again before the kernel kills the pod.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: motiond
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: shard
spec:
  serviceName: motiond
  # Keep equal to shard_count in configmap.yaml.
  replicas: 2
  # Shards are independent: start and replace them all at once.
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: motiond
      app.kubernetes.io/component: shard
  template:
    metadata:
      labels:
        app.kubernetes.io/name: motiond
        app.kubernetes.io/component: shard
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9108"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM drains for drain_seconds (5 s) and closes with linger_ms (1 s).
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: motiond
          image: motiond:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve", "--config", "/etc/motiond/motiond.toml"]
          env:
            # The pod's ordinal (Kubernetes >= 1.28 labels each StatefulSet pod with it).
            - name: MOTIOND_SHARD_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['apps.kubernetes.io/pod-index']
          ports:
            - name: ingest
              containerPort: 5555
            - name: publish
              containerPort: 5556
            - name: http
              containerPort: 9108
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              # No CPU limit below two cores: throttling shows as latency.
              cpu: "2"
              memory: 1Gi
          startupProbe:
            # Loading, verifying and smoke-testing the bundle (TimeoutStartSec=60s in the unit).
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            # 503 while loading, reloading (SIGHUP) and stopping.
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            # 503 once the loop has not run for 10 s: it is stuck.
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/motiond
              readOnly: true
            - name: bundles
              mountPath: /bundles
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: motiond-config
        - name: bundles
          persistentVolumeClaim:
            claimName: motiond-bundles
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
