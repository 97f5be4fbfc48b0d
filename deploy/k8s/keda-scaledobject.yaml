# Replicas = the cameras' target fps over what one replica measures (the threshold; measure
# yours with `make bench`). Scale up fast, down slowly: a scale-down moves cameras.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: mohe
  labels:
    app.kubernetes.io/name: mohe
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mohe
  minReplicaCount: 2
  maxReplicaCount: 30
  pollingInterval: 15
  cooldownPeriod: 600
  # if Prometheus cannot be read, hold a safe size instead of guessing
  fallback:
    failureThreshold: 3
    replicas: 3
  advanced:
    horizontalPodAutoscalerConfig:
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
  triggers:
    - type: prometheus
      metricType: AverageValue
      metadata:
        serverAddress: http://prometheus-operated.monitoring.svc:9090
        # each camera counted once, whichever replica reports it
        query: sum(max by (camera) (mohe_source_target_fps))
        # frames per second one replica measures
        threshold: "20"
