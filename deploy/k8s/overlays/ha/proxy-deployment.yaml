# The consistent-hash proxy in front of the replicas (two pods; both hash the same way, so either
# sends a session's requests to the same replica).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: microswim-proxy
  labels:
    app.kubernetes.io/name: microswim-proxy
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: microswim-proxy
  template:
    metadata:
      labels:
        app.kubernetes.io/name: microswim-proxy
    spec:
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 101
        runAsGroup: 101
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: nginx
          image: nginxinc/nginx-unprivileged:1.28-alpine
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          resources:
            requests:
              cpu: 100m
              memory: 32Mi
            limits:
              cpu: "1"
              memory: 128Mi
          readinessProbe:
            httpGet:
              path: /proxy-healthz
              port: http
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /proxy-healthz
              port: http
            periodSeconds: 10
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: config
              mountPath: /etc/nginx/conf.d
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: microswim-proxy
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
