# Redis for the fleet: one pod with an append-only file on a volume. For a managed Redis
# leave this file out (see README.md here).
apiVersion: v1
kind: Service
metadata:
  name: mohe-redis
  labels:
    app.kubernetes.io/name: mohe-redis
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: mohe-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mohe-redis
  labels:
    app.kubernetes.io/name: mohe-redis
spec:
  serviceName: mohe-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mohe-redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mohe-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: redis
          image: redis:7.2
          args:
            - --appendonly
            - "yes"
            - --appendfsync
            - everysec
            - --maxmemory-policy
            - noeviction
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            periodSeconds: 10
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 2Gi
