# kubectl apply -f deploy/kserve/servingruntime.yaml -f deploy/kserve/inferenceservice.yaml
# Clients then speak v2 to the InferenceService's URL: POST /v2/models/monoresmatch/infer (tritonclient.http,
# KServe's InferenceRESTClient, curl). RawDeployment: a plain Deployment + HPA on CPU, no Knative (inference
# is CPU-bound and each replica's queue is bounded, so CPU is the scaling signal, as in deploy/kubernetes).
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: monoresmatch
  labels:
    app.kubernetes.io/name: monoresmatch
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 8
    scaleMetric: cpu
    scaleTarget: 70
    model:
      modelFormat:
        name: monoresmatch-onnx
        version: "1"
      runtime: monoresmatch-runtime
      protocolVersion: v2
      # The folder holding monoresmatch.onnx: a PVC (as in deploy/kubernetes/overlays/model-pvc), or s3://, gs://...
      storageUri: pvc://monoresmatch-model/
