# kubectl apply -k deploy/k8s: the single-replica deployment (overlays/single).
# The replicated one: kubectl apply -k deploy/k8s/overlays/ha (docs/scale-out.md).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - overlays/single
