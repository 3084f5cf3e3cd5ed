# Headless: every shard has a name of its own (motiond-0.motiond, motiond-1.motiond,
# ...), since a stream must reach the shard crc32(id) mod shard_count and
# subscribers connect to every shard's publish port.
apiVersion: v1
kind: Service
metadata:
  name: motiond
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: shard
spec:
  clusterIP: None
  # Producers may resolve a shard before it is ready: PUSH queues until it is.
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: shard
  ports:
    - name: ingest
      port: 5555
      targetPort: ingest
    - name: publish
      port: 5556
      targetPort: publish
    - name: http
      port: 9108
      targetPort: http
