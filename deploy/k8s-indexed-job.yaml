# facetrack batch as a Kubernetes Indexed Job: pod I of `completions` does shard I of the
# manifest (`--shards` reads JOB_COMPLETION_INDEX, which Kubernetes sets in every pod of
# an Indexed Job). Keep `--shards` equal to `completions` (tests/batch.rs checks).
#
# Every pod mounts the same volume: the videos, the manifest (paths relative to its
# folder, or absolute inside the pod) and the shared output folder. A pod whose shard
# had a failed video exits non-zero and is retried (backoffLimit); the retry skips the
# videos finished before and redoes the rest (see docs/batch.md).
#
#   kubectl apply -f deploy/k8s-indexed-job.yaml
#   kubectl get pods -l job-name=facetrack-batch
apiVersion: batch/v1
kind: Job
metadata:
  name: facetrack-batch
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 8
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: facetrack
          # An image with the facetrack binary and OpenCV 4.6 (Debian 12: libopencv-dev).
          image: facetrack:latest
          command: ["facetrack"]
          args: ["batch", "/data/manifest.txt", "--out", "/data/out", "--shards", "4", "--jobs", "2"]
          env:
            - name: FACETRACK_MODEL
              value: /data/models/candide3.wfm
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: facetrack-data
