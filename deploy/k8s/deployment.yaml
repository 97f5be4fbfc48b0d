apiVersion: apps/v1
kind: Deployment
metadata:
  name: mohe
  labels:
    app.kubernetes.io/name: mohe
spec:
  replicas: 3
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: mohe
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # one new pod first, then one old pod out: capacity never drops during a rollout
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mohe
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: the replica stops its cameras and releases their leases at once (about a
      # second for the others to take them), then drains its requests. preStop first lets
      # the Service drop the pod from its endpoints so no new request arrives meanwhile.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: mohe
      containers:
        - name: mohe
          image: mohe:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: MOHE_REDIS_URL
              value: redis://mohe-redis:6379/0
            # For a managed Redis, from a Secret instead:
            # valueFrom: {secretKeyRef: {name: mohe-redis, key: url}}
            - name: MOHE_LEASE_TTL_S
              value: "10"
            - name: MOHE_MAX_CAMERAS
              value: "150"
            - name: MOHE_CALIBRATIONS
              value: /app/seed-profiles
            - name: MOHE_ENVIRONMENT
              value: production
            # The ingress controller's pod network (narrow it to yours): the per-address
            # budgets then count the client its X-Forwarded-For names, not the ingress.
            - name: MOHE_TRUSTED_PROXIES
              value: "10.0.0.0/8"
            - name: MOHE_API_KEY
              valueFrom:
                secretKeyRef:
                  name: mohe-api-key
                  key: key
            # MOHE_REPLICA_ID is left unset: the pod's hostname plus a boot nonce, so a
            # restarted container never takes its predecessor's leases for its own.
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 2Gi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            # 503 while the model warms up or Redis is unreachable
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
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: seed-profiles
              mountPath: /app/seed-profiles
              readOnly: true
      volumes:
        - name: seed-profiles
          configMap:
            name: mohe-profiles
