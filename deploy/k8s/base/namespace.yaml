apiVersion: v1
kind: Namespace
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
    # The pod runs as non-root with a read-only root filesystem and no capabilities.
    pod-security.kubernetes.io/enforce: restricted
