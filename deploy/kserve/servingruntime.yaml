# A KServe runtime for the depth service: its own container (mrm-serve) speaking the Open Inference Protocol
# over REST (v2) on KServe's port 8080 and over gRPC (grpc-v2) on KServe's port 8081, the port named h2c (HTTP/2
# cleartext), from the same process, model and queue. The InferenceService (inferenceservice.yaml) selects it
# by model format; KServe's storage initializer puts the model from `storageUri` in /mnt/models.
apiVersion: serving.kserve.io/v1alpha1
kind: ServingRuntime
metadata:
  name: monoresmatch-runtime
  labels:
    app.kubernetes.io/name: monoresmatch
spec:
  annotations:
    prometheus.kserve.io/port: "8080"
    prometheus.kserve.io/path: /metrics
  supportedModelFormats:
    - name: monoresmatch-onnx
      version: "1"
      autoSelect: true
  protocolVersions:
    - v2
    - grpc-v2
  containers:
    - name: kserve-container
      image: monoresmatch-serve:0.1.0
      ports:
        - name: http1
          containerPort: 8080
          protocol: TCP
        - name: h2c
          containerPort: 8081
          protocol: TCP
      env:
        - name: MRM_HOST
          value: "0.0.0.0"
        - name: MRM_PORT
          value: "8080"
        - name: MRM_GRPC_PORT
          value: "8081"
        - name: MRM_MODEL_PATH
          value: /mnt/models/monoresmatch.onnx
        - name: MRM_THREADS
          value: "2"
        - name: MRM_QUEUE_SIZE
          value: "8"
        - name: MRM_TIMEOUT_S
          value: "30"
        - name: MRM_LOG_FORMAT
          value: json
      resources:
        requests:
          cpu: "2"
          memory: 1536Mi
        limits:
          cpu: "2"
          memory: 3Gi
      securityContext:
        allowPrivilegeEscalation: false
        readOnlyRootFilesystem: true
        runAsNonRoot: true
        runAsUser: 10001
        capabilities:
          drop: ["ALL"]
      startupProbe:
        httpGet:
          path: /v2/health/ready
          port: 8080
        periodSeconds: 5
        timeoutSeconds: 3
        failureThreshold: 60
      readinessProbe:
        httpGet:
          path: /v2/health/ready
          port: 8080
        periodSeconds: 10
        timeoutSeconds: 3
      livenessProbe:
        httpGet:
          path: /v2/health/live
          port: 8080
        periodSeconds: 20
        timeoutSeconds: 5
