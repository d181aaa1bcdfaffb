# No SQLite file: the store is PostgreSQL.
$patch: delete
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: microswim-data
