# The fallback autoscaler when KEDA is not installed: CPU only. Apply it instead of
# ../keda-scaledobject.yaml, never beside it.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mohe
  labels:
    app.kubernetes.io/name: mohe
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mohe
  minReplicas: 2
  maxReplicas: 30
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 900
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
