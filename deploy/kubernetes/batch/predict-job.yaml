# Depth over a folder of images with `mrm-predict`, on the served image (its model in /models), in N shards:
# completions = N pods, pod K (JOB_COMPLETION_INDEX) runs `--shard K/N`. A failed shard is retried on its own
# (backoffLimitPerIndex) without stopping the others; re-applying the Job after it ends runs every shard again
# and rewrites the same files (the outputs are deterministic). Keep the /N in `args` equal to `completions`.
apiVersion: batch/v1
kind: Job
metadata:
  name: monoresmatch-predict
  labels:
    app.kubernetes.io/name: monoresmatch
    app.kubernetes.io/component: batch-predict
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 2
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: monoresmatch
        app.kubernetes.io/component: batch-predict
    spec:
      restartPolicy: Never  # backoffLimitPerIndex retries a shard in a new pod
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: predict
          image: monoresmatch-serve:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["mrm-predict"]
          # $(JOB_COMPLETION_INDEX): the Job controller sets it in every pod of an Indexed Job.
          args:
            - --model
            - /models/monoresmatch.onnx
            - --output-dir
            - /data/out/disparity
            - --threads
            - "2"
            - --shard
            - $(JOB_COMPLETION_INDEX)/8
            - /data/images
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
          volumeMounts:
            - name: data
              mountPath: /data
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: monoresmatch-data
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
