# kubectl apply -k deploy/kubernetes                      the model in the image layer (base/)
# kubectl apply -k deploy/kubernetes/overlays/model-pvc   the model on a PersistentVolumeClaim
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - base
