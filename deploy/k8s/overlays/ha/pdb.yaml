# A drain takes at most one replica at a time: its sessions move to the others (it releases their
# leases on SIGTERM, so they move at once) and its running jobs go back to the queue.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: microswim
      app.kubernetes.io/component: server
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: microswim-proxy
  labels:
    app.kubernetes.io/name: microswim-proxy
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: microswim-proxy
