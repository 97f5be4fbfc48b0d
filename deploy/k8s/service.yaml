# Every replica answers every route, so a plain ClusterIP Service spreads the requests.
apiVersion: v1
kind: Service
metadata:
  name: mohe
  labels:
    app.kubernetes.io/name: mohe
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: mohe
  ports:
    - name: http
      port: 80
      targetPort: http
