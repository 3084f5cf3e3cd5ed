# VARIANT: kubectl apply -k deploy/k8s/kafka, with a motiond that has
# `serve --ingest kafka://...` (see deployment.yaml). The bundle volume is the
# shards' (kubectl apply -f deploy/k8s/bundles-pvc.yaml first when they do not run).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - configmap.yaml
  - service.yaml
  - deployment.yaml
  - pdb.yaml
