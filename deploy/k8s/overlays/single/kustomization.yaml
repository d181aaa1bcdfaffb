# The single-replica deployment: one pod, SQLite on a PVC (deploy/k8s/base as it is).
#   kubectl apply -k deploy/k8s/overlays/single      (the same as kubectl apply -k deploy/k8s)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
