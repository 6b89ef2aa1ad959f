# The dataset and the outputs: images under /data/images, stereo lists under /data/kitti, maps written under
# /data/out by every shard's pod at once, on any node: ReadWriteMany (NFS, CephFS, EFS, Filestore...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: monoresmatch-data
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 200Gi
