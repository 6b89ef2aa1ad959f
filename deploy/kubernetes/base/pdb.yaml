apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: monoresmatch
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: monoresmatch
