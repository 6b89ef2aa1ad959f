# SGM proxy labels (`mrm-proxy`) for every pair of a stereo list, in N shards: pod K runs `--shard K/N` (pair i
# of the list goes to shard i mod N). mrm-proxy skips pairs whose proxies exist, so re-applying the Job after a
# failure resumes: only the missing pairs are computed. The served image carries the service only; this one
# adds the `proxy` extra (Dockerfile.proxy beside this file). Keep the /N in `args` equal to `completions`.
apiVersion: batch/v1
kind: Job
metadata:
  name: monoresmatch-proxy
  labels:
    app.kubernetes.io/name: monoresmatch
    app.kubernetes.io/component: batch-proxy
spec:
  completionMode: Indexed
  completions: 16
  parallelism: 8
  backoffLimitPerIndex: 2
  maxFailedIndexes: 4
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: monoresmatch
        app.kubernetes.io/component: batch-proxy
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: proxy
          image: monoresmatch-proxy:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["mrm-proxy"]
          args:
            - --filenames
            - /data/kitti/filenames.txt
            - --data-root
            - /data/kitti
            - --output-root
            - /data/out/proxy
            - --workers
            - "2"
            - --shard
            - $(JOB_COMPLETION_INDEX)/16
          env:
            # numba compiles the SGM kernels at start-up; its cache must be writable.
            - name: NUMBA_CACHE_DIR
              value: /tmp/numba
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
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
            sizeLimit: 1Gi
