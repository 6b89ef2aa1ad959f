# The model from a PersistentVolumeClaim instead of the image layer: the same image serves any export.
# Fill the volume once (e.g. `kubectl cp models/monoresmatch.onnx <pod>:/models/`, and its .xml + .bin for an
# int8 export, from a helper pod that mounts it read-write); every replica mounts it read-only on /models, over the image's copy.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
  - pvc.yaml
patches:
  - path: model-volume.yaml
    target:
      group: apps
      version: v1
      kind: Deployment
      name: monoresmatch
