# Inference is CPU-bound and each pod's queue is bounded, so CPU utilisation is the load signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: monoresmatch
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: monoresmatch
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
