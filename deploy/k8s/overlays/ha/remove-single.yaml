# The single-replica Deployment is replaced by the StatefulSet.
$patch: delete
apiVersion: apps/v1
kind: Deployment
metadata:
  name: microswim
