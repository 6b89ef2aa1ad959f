# Depth and SGM proxies over a whole dataset, as Indexed Jobs on the data PersistentVolumeClaim (docs/batch.md):
#   kubectl apply -f deploy/kubernetes/batch/pvc.yaml            once; fill /data (images, lists) from a helper pod
#   kubectl apply -k deploy/kubernetes/batch                     both Jobs (or -f predict-job.yaml / proxy-job.yaml)
# Pod K of a Job with N completions runs `--shard K/N`: item i of the sorted listing goes to shard i mod N.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - predict-job.yaml
  - proxy-job.yaml
images:
  - name: monoresmatch-serve
    newTag: 0.1.0
  - name: monoresmatch-proxy
    newTag: 0.1.0
