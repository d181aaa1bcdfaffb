# SQLite store (MICROSWIM_DB_PATH=/var/lib/microswim/microswim.db). ReadWriteOnce: only the single
# replica mounts it (see the comment in deployment.yaml). Uses the cluster's default StorageClass.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: microswim-data
  labels:
    app.kubernetes.io/name: microswim
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
