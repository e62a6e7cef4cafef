apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dmin-serve
  labels:
    app.kubernetes.io/name: dmin-serve
    app.kubernetes.io/component: api
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: dmin-serve
  minReplicas: 2
  maxReplicas: 8
  metrics:
    # Utilisation of the CPU request (one core): a process is GIL-bound near one core, so
    # 70 % leaves headroom for bursts while new pods start (docs/deploy.md, "Scaling").
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      # Artists' traffic comes in bursts; do not drop pods between them.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
