apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: monoresmatch-model
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  # ReadOnlyMany: every replica, on any node, mounts the same model.
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 1Gi
