apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: dmin-serve
  labels:
    app.kubernetes.io/name: dmin-serve
    app.kubernetes.io/component: api
spec:
  # Node drains take one pod at a time; with minReplicas 2 one always serves.
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: dmin-serve
      app.kubernetes.io/component: api
