# The depth service, one CPU replica per pod. Sized for the 384x1280 export (see deploy/README.md):
# 2 cores (MRM_THREADS = the CPU limit, so onnxruntime never oversubscribes its quota) and the memory the
# process peaks at plus headroom. The model comes from the image layer (the Dockerfile copies models/ to
# /models); overlays/model-pvc mounts it from a PersistentVolumeClaim instead.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: monoresmatch
  labels:
    app.kubernetes.io/name: monoresmatch
    app.kubernetes.io/component: depth-service
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: monoresmatch
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: monoresmatch
        app.kubernetes.io/component: depth-service
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # > MRM_SHUTDOWN_TIMEOUT_S + the preStop sleep: in-flight requests finish before SIGKILL.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: monoresmatch
      containers:
        - name: monoresmatch
          image: monoresmatch-serve:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: grpc
              containerPort: 8081
              protocol: TCP
          env:
            - name: MRM_HOST
              value: "0.0.0.0"
            - name: MRM_PORT
              value: "8000"
            - name: MRM_GRPC_PORT
              value: "8081"
            - name: MRM_MODEL_PATH
              value: /models/monoresmatch.onnx
            - name: MRM_THREADS
              value: "2"
            - name: MRM_MAX_CONCURRENCY
              value: "1"
            - name: MRM_QUEUE_SIZE
              value: "8"
            - name: MRM_TIMEOUT_S
              value: "30"
            - name: MRM_SHUTDOWN_TIMEOUT_S
              value: "30"
            - name: MRM_WARMUP_RUNS
              value: "1"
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
            privileged: false
            capabilities:
              drop: ["ALL"]
          # Loading + compiling + one warm-up inference: seconds on 2 cores; up to 5 min are allowed (slow
          # nodes, a cold OpenVINO compile) before the kubelet gives up and restarts the container.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 20
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Let the endpoints controller take the pod out of the Service before SIGTERM arrives.
            preStop:
              sleep:
                seconds: 5
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        # The root filesystem is read-only; Python, onnxruntime and OpenVINO may still want a scratch /tmp.
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
