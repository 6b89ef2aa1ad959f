# Depth over a dataset with `mrm-predict --engine ray` on a KubeRay cluster made for the run and torn down after
# it (docs/batch.md). Needs the KubeRay operator (its RayJob CRD, ray.io/v1). The image is the served image
# with Ray added (mrm-predict's Ray engine; same Ray version as `rayVersion`): head and workers must run the
# same Ray and Python. Every pod mounts the data claim of deploy/kubernetes/batch/pvc.yaml on /data.
#   docker build -t monoresmatch-serve:0.1.0 .                                   # from the repository root
#   docker build -f deploy/kubernetes/ray/Dockerfile -t monoresmatch-ray:0.1.0 .
#   kubectl apply -f deploy/kubernetes/batch/pvc.yaml -f deploy/kubernetes/ray/rayjob.yaml
#   kubectl logs -f job/monoresmatch-predict-ray      # the submitter: the entrypoint's output
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: monoresmatch-predict-ray
  labels:
    app.kubernetes.io/name: monoresmatch
    app.kubernetes.io/component: batch-ray
spec:
  entrypoint: >-
    mrm-predict --engine ray --model /models/monoresmatch.onnx --output-dir /data/out/disparity
    --threads 2 /data/images
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 86400
  backoffLimit: 1
  rayClusterSpec:
    rayVersion: "2.49.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head schedules; inference runs on the workers
      template:
        spec:
          automountServiceAccountToken: false
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            fsGroup: 10001
          containers:
            - name: ray-head
              image: monoresmatch-ray:0.1.0
              imagePullPolicy: IfNotPresent
              ports:
                - name: gcs-server
                  containerPort: 6379
                - name: dashboard
                  containerPort: 8265
                - name: client
                  containerPort: 10001
              resources:
                requests:
                  cpu: "1"
                  memory: 2Gi
                limits:
                  cpu: "1"
                  memory: 2Gi
              securityContext:
                allowPrivilegeEscalation: false
                capabilities:
                  drop: ["ALL"]
              volumeMounts:
                - name: data
                  mountPath: /data
          volumes:
            - name: data
              persistentVolumeClaim:
                claimName: monoresmatch-data
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
        minReplicas: 1
        maxReplicas: 8
        rayStartParams: {}
        template:
          spec:
            automountServiceAccountToken: false
            securityContext:
              runAsNonRoot: true
              runAsUser: 10001
              runAsGroup: 10001
              fsGroup: 10001
            containers:
              - name: ray-worker
                image: monoresmatch-ray:0.1.0
                imagePullPolicy: IfNotPresent
                resources:
                  requests:
                    cpu: "2"
                    memory: 3Gi
                  limits:
                    cpu: "2"
                    memory: 3Gi
                securityContext:
                  allowPrivilegeEscalation: false
                  capabilities:
                    drop: ["ALL"]
                volumeMounts:
                  - name: data
                    mountPath: /data
            volumes:
              - name: data
                persistentVolumeClaim:
                  claimName: monoresmatch-data
