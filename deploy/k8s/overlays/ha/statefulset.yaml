# microswim replicas sharing the PostgreSQL store (docs/scale-out.md).
#
# A StatefulSet for stable names: the pod name is the replica's replica_id in session leases, and
# microswim-N.microswim-replicas is its address in the proxy's upstream. No volume: everything
# durable is in PostgreSQL. Readiness (/readyz) is 200 once the store is connected and migrated
# (the process exits if it cannot be); a session is rebuilt by replay when a replica takes its
# lease, so a replica is ready at once however many sessions the store holds.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: microswim
  labels:
    app.kubernetes.io/name: microswim
    app.kubernetes.io/component: server
spec:
  serviceName: microswim-replicas
  replicas: 3
  podManagementPolicy: Parallel
  revisionHistoryLimit: 3
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: microswim
      app.kubernetes.io/component: server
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
      # SIGTERM: leases released (the sessions move at once), running jobs back to the queue,
      # WebSockets closed with 1001 (the clients reconnect through the proxy).
      terminationGracePeriodSeconds: 30
      enableServiceLinks: false
      automountServiceAccountToken: false
      affinity:
        podAntiAffinity:
          preferredDuringSchedulingIgnoredDuringExecution:
            - weight: 100
              podAffinityTerm:
                topologyKey: kubernetes.io/hostname
                labelSelector:
                  matchLabels:
                    app.kubernetes.io/name: microswim
                    app.kubernetes.io/component: server
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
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
            - name: metrics
              containerPort: 9090
              protocol: TCP
          env:
            - name: MICROSWIM_CONFIG
              value: /etc/microswim/config.toml
            - name: MICROSWIM_LISTEN
              value: 0.0.0.0:8080
            - name: MICROSWIM_LOG_FORMAT
              value: json
            - name: MICROSWIM_METRICS_LISTEN
              value: 0.0.0.0:9090
            - name: MICROSWIM_DB_URL
              valueFrom:
                secretKeyRef:
                  name: microswim-postgres
                  key: url
            - name: MICROSWIM_REPLICA_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: MICROSWIM_BOOTSTRAP_KEY
              valueFrom:
                secretKeyRef:
                  name: microswim-bootstrap
                  key: bootstrap-key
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
            periodSeconds: 2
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
            - name: config
              mountPath: /etc/microswim
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: microswim-config
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
