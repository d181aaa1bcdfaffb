# TLS is the ingress's job: the service speaks plain HTTP inside the cluster, and API keys must
# only cross the network encrypted. This Ingress (ingress-nginx) terminates TLS with the
# certificate in Secret microswim-tls (e.g. from cert-manager) and forwards REST and WebSocket
# traffic. /metrics on this port is admin-only; Prometheus scrapes the separate, cluster-internal
# metrics port (9090) of the pods instead.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
  annotations:
    nginx.ingress.kubernetes.io/ssl-redirect: "true"
    # WebSocket streams: idle timeouts well above ws_ping_interval_secs (15 s).
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    # Job submissions carry CSVs inline (up to 4 MiB).
    nginx.ingress.kubernetes.io/proxy-body-size: "8m"
spec:
  ingressClassName: nginx
  tls:
    - hosts: [microswim.lab.example]
      secretName: microswim-tls
  rules:
    - host: microswim.lab.example
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: microswim
                port:
                  name: http
