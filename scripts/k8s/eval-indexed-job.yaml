# The sharded evaluation as a Kubernetes Indexed Job (docs/cluster.md): one pod per shard, one GPU
# each; the completion index is the shard. Not tested here (no cluster); the commands are the
# ones scripts/slurm/shard.sbatch runs. Before it: the trained run on the shared volume (RUN);
# after it: a pod (or any machine) running `adaplan merge $RESULTS --results $RESULTS`.
apiVersion: batch/v1
kind: Job
metadata:
  name: adaplan-eval
spec:
  completionMode: Indexed
  completions: 8          # shards
  parallelism: 8
  backoffLimit: 2         # a failed shard is retried alone
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: adaplan:latest          # an image with the checkout and target/release/adaplan
          workingDir: /work/adaplan
          env:
            - name: SHARDS
              value: "8"
            - name: CONFIG
              value: configs/paper.toml
            - name: RUN
              value: /data/runs/paper
            - name: RESULTS
              value: /data/results/paper
          command: ["bash", "-c"]
          args:
            - >-
              target/release/adaplan eval planners -c "$CONFIG" --out "$RUN" --results "$RESULTS"
              --shard "$JOB_COMPLETION_INDEX/$SHARDS" &&
              target/release/adaplan sweep -c "$CONFIG" --out "$RUN" --results "$RESULTS"
              --shard "$JOB_COMPLETION_INDEX/$SHARDS"
          resources:
            limits:
              nvidia.com/gpu: 1
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: adaplan-data
