# The replicated deployment: 3 replicas sharing a PostgreSQL store (an existing server: its URL in
# Secret microswim-postgres), nginx in front hashing on the session id, a PodDisruptionBudget.
#   kubectl apply -k deploy/k8s/overlays/ha
# What it reuses from deploy/k8s/base: namespace, bootstrap-key Secret, Service, Ingress (pointed at the
# proxy here) and the ConfigMap (replaced here); the single Deployment and its PVC are removed.
# How sessions and jobs move between replicas: docs/scale-out.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: microswim
resources:
  - ../../base
  - statefulset.yaml
  - service-replicas.yaml
  - pdb.yaml
  - postgres-secret.yaml
  - proxy-config.yaml
  - proxy-deployment.yaml
  - proxy-service.yaml
patches:
  - path: remove-single.yaml
  - path: remove-single-pvc.yaml
  - path: ingress-to-proxy.yaml
  - path: config-ha.yaml
images:
  - name: microswim
    newTag: 0.1.0
