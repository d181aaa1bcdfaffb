# The Ingress forwards to the consistent-hash proxy, which picks the replica of each session.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: microswim
spec:
  rules:
    - host: microswim.lab.example
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: microswim-proxy
                port:
                  name: http
