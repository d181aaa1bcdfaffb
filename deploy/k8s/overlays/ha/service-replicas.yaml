# Headless Service of the StatefulSet: each replica gets a stable DNS name,
# microswim-N.microswim-replicas.microswim.svc.cluster.local, which the proxy's upstream lists.
# publishNotReadyAddresses: false, so a replica leaves DNS while it is not ready.
apiVersion: v1
kind: Service
metadata:
  name: microswim-replicas
  labels:
    app.kubernetes.io/name: microswim
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: microswim
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
