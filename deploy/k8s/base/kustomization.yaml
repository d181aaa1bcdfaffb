# The manifests both overlays start from (overlays/single uses them as they are).
# kubectl apply -k deploy/k8s      (the single overlay; or: kubectl kustomize deploy/k8s)
# Set the image you pushed with:  cd deploy/k8s/base && kustomize edit set image microswim=REGISTRY/microswim:TAG
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: microswim
resources:
  - namespace.yaml
  - configmap.yaml
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - secret.yaml
  - ingress.yaml
images:
  - name: microswim
    newTag: 0.1.0
