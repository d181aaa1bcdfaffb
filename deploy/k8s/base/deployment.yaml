# microswim Deployment.
#
# replicas: 1 and strategy: Recreate are deliberate. Sessions (estimator state, WebSocket streams)
# live in the memory of one process, and the store is a local SQLite file on a ReadWriteOnce PVC.
# A second replica would not see the first one's sessions, and two pods must never open the same
# SQLite file, so a RollingUpdate (new pod up before the old one stops) is not possible. Scaling out
# needs sticky routing by session id (e.g. consistent hashing on /v1/sessions/{id}) plus a shared or
# per-replica store; until then, scale up (resources, max_sessions) instead of out.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
    app.kubernetes.io/component: server
spec:
  replicas: 1
  revisionHistoryLimit: 3
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: microswim
  template:
    metadata:
      labels:
        app.kubernetes.io/name: microswim
        app.kubernetes.io/component: server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM -> readiness 503, WebSockets closed with 1001, up to shutdown_grace_secs (10 s) for
      # in-flight requests; 30 s leaves margin before SIGKILL.
      terminationGracePeriodSeconds: 30
      # Service links would inject MICROSWIM_PORT, MICROSWIM_SERVICE_HOST, ... for the Service named
      # "microswim", which collide with the MICROSWIM_<KEY> configuration variables.
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: microswim
          image: microswim:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            # GET /metrics only, open: for Prometheus inside the cluster (not in the Service).
            - name: metrics
              containerPort: 9090
              protocol: TCP
          env:
            - name: MICROSWIM_CONFIG
              value: /etc/microswim/config.toml
            - name: MICROSWIM_LISTEN
              value: 0.0.0.0:8080
            - name: MICROSWIM_DB_PATH
              value: /var/lib/microswim/microswim.db
            - name: MICROSWIM_LOG_FORMAT
              value: json
            - name: MICROSWIM_METRICS_LISTEN
              value: 0.0.0.0:9090
            # auth = auto: keys required on 0.0.0.0; the bootstrap admin key from the Secret.
            - name: MICROSWIM_BOOTSTRAP_KEY
              valueFrom:
                secretKeyRef:
                  name: microswim-bootstrap
                  key: bootstrap-key
            # The root filesystem is read-only; SQLite's temporary files go to the /tmp emptyDir.
            - name: SQLITE_TMPDIR
              value: /tmp
          # Sized for ~1000 concurrent sessions (max_sessions = 1024 in the ConfigMap): the estimator
          # step is cheap, CARE solves and jobs are the CPU peaks; memory is per-session state plus
          # per-WebSocket send queues (ws_queue_depth).
          resources:
            requests:
              cpu: 250m
              memory: 128Mi
            limits:
              cpu: "2"
              memory: 512Mi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 30
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/microswim
            - name: config
              mountPath: /etc/microswim
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: microswim-data
        - name: config
          configMap:
            name: microswim-config
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
