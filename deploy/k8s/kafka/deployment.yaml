# VARIANT, NOT APPLIED BY deploy/k8s/kustomization.yaml: replicas that consume
# a Kafka topic instead of ZeroMQ shards (issue 14, section 2). It needs a
# motiond with `serve --ingest kafka://HOST:PORT/TOPIC?group=NAME`; the
# ZeroMQ-only daemon of this release refuses that flag. Kafka assigns the
# topic's partitions (keyed by stream id) to the replicas of one group, so the
# replicas are interchangeable: a Deployment, no shard_index, no shard_count.
#
# Resources as for a shard (../statefulset.yaml): each replica holds the
# streams of its partitions.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: motiond-kafka
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: kafka-replica
spec:
  # At most the topic's partition count: more replicas would sit idle.
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: motiond
      app.kubernetes.io/component: kafka-replica
  template:
    metadata:
      labels:
        app.kubernetes.io/name: motiond
        app.kubernetes.io/component: kafka-replica
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9108"
        prometheus.io/path: /metrics
    spec:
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
          # HOST:PORT of the brokers, the topic, the consumer group: set them here.
          args:
            - serve
            - --config
            - /etc/motiond/motiond.toml
            - --ingest
            - kafka://kafka:9092/motion-frames?group=motiond
          ports:
            - name: publish
              containerPort: 5556
            - name: http
              containerPort: 9108
          resources:
            requests:
              cpu: "1"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 1Gi
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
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
            name: motiond-kafka-config
        - name: bundles
          persistentVolumeClaim:
            claimName: motiond-bundles
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
