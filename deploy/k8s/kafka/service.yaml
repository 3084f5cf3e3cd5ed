# VARIANT (see deployment.yaml): every replica publishes its own predictions,
# so subscribers connect to each one; a headless Service lists their addresses.
apiVersion: v1
kind: Service
metadata:
  name: motiond-kafka
  labels:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: kafka-replica
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: motiond
    app.kubernetes.io/component: kafka-replica
  ports:
    - name: publish
      port: 5556
      targetPort: publish
    - name: http
      port: 9108
      targetPort: http
