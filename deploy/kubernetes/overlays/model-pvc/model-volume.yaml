# JSON 6902 patch of the Deployment: a read-only volume from the claim, mounted on /models.
- op: add
  path: /spec/template/spec/volumes/-
  value:
    name: model
    persistentVolumeClaim:
      claimName: monoresmatch-model
      readOnly: true
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value:
    name: model
    mountPath: /models
    readOnly: true
