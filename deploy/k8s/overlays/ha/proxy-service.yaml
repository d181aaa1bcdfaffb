# The proxy's Service: the Ingress's backend in this overlay.
apiVersion: v1
kind: Service
metadata:
  name: microswim-proxy
  labels:
    app.kubernetes.io/name: microswim-proxy
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: microswim-proxy
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
