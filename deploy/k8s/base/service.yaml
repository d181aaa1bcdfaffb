# ClusterIP Service for HTTP and WebSocket (/v1/sessions/{id}/stream) on port 8080.
# An Ingress in front of it must allow WebSocket upgrades and idle timeouts above
# ws_ping_interval_secs (15 s).
apiVersion: v1
kind: Service
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: microswim
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
