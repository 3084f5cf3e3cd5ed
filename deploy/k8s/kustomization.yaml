# kubectl apply -k deploy/k8s        (the ZeroMQ shards; deploy/README.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - bundles-pvc.yaml
  - service.yaml
  - statefulset.yaml
  - pdb.yaml
