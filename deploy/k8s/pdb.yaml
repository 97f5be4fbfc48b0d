# A node drain takes one replica at a time; its cameras move to the others in about a second.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mohe
  labels:
    app.kubernetes.io/name: mohe
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: mohe
