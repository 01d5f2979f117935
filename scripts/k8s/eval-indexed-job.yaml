# One FlexVLN shard per completion index of a Kubernetes Indexed Job
# (docs/sweeps-and-sharding.md, "Slurm and Kubernetes").
#
#   kubectl apply -f scripts/k8s/eval-indexed-job.yaml
#   kubectl wait --for=condition=complete job/flexvln-eval --timeout=24h
#   kubectl apply -f scripts/k8s/merge-job.yaml
#
# Pod I runs shard I of N into $FLEXVLN_OUT/shard-I on the shared volume. A pod that runs an
# index again -- its container restarted after a crash or an OOM kill, or the pod recreated
# after its node went away -- finds the shard's manifest and continues it with
# `flexvln eval --resume` (finished episodes kept), never failing on the existing run.
#
# Configure it with the environment below (a Job's pod template cannot change once the Job
# exists: edit this file, or delete the Job and apply it again, which resumes every shard):
#   FLEXVLN_CONFIG       experiment file (in the image)   default configs/reverie_val_unseen_gpt4o_mini_openai.toml
#   FLEXVLN_OUT          the run's directory (shared)     default /runs/flexvln-eval
#   FLEXVLN_SHARD_COUNT  N: keep it equal to spec.completions (flexvln also reads it, with
#                        JOB_COMPLETION_INDEX, when no --shard is given)     default 4
#   FLEXVLN_BIN          the flexvln binary in the image  default flexvln
#   FLEXVLN_SELECT       episode selection when a shard starts (not on resume), e.g.
#                        "--limit 40" or "--episodes 4634_2,4634_3"           default: all
#   FLEXVLN_EVAL_ARGS    more `flexvln eval` flags, on start and resume, e.g. "--concurrency 16"
#   FLEXVLN_DATA         the data root (fetch it once: flexvln data fetch)    default /runs/data
#   OPENAI_API_KEY       from the Secret `openai` (key `key`); never in this file
# The volume must be ReadWriteMany when pods land on several nodes. For a rate limit shared
# by all pods instead of rpm/N each, give the model a Redis limiter in the config
# (docs/sweeps-and-sharding.md, "Rate limits across shards").
apiVersion: batch/v1
kind: Job
metadata:
  name: flexvln-eval
spec:
  completionMode: Indexed
  completions: 4 # = FLEXVLN_SHARD_COUNT
  parallelism: 4
  backoffLimit: 8 # container restarts across all indexes before the Job fails
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: eval
          image: your-registry/flexvln:latest
          resources:
            requests: {cpu: "2", memory: 4Gi}
          env:
            - {name: FLEXVLN_CONFIG, value: configs/reverie_val_unseen_gpt4o_mini_openai.toml}
            - {name: FLEXVLN_OUT, value: /runs/flexvln-eval}
            - {name: FLEXVLN_SHARD_COUNT, value: "4"}
            - {name: FLEXVLN_BIN, value: flexvln}
            - {name: FLEXVLN_SELECT, value: ""}
            - {name: FLEXVLN_EVAL_ARGS, value: ""}
            - {name: FLEXVLN_DATA, value: /runs/data}
            - {name: OPENAI_API_KEY, valueFrom: {secretKeyRef: {name: openai, key: key}}}
          command:
            - /bin/sh
            - -c
            - |
              set -eu
              i="$JOB_COMPLETION_INDEX"
              n="${FLEXVLN_SHARD_COUNT:-4}"
              out="${FLEXVLN_OUT:-/runs/flexvln-eval}"
              bin="${FLEXVLN_BIN:-flexvln}"
              shard="$out/shard-$i"
              mkdir -p "$out"
              echo "flexvln-eval: shard $i/$n -> $shard"
              if [ -f "$shard/manifest.json" ]; then
                echo "flexvln-eval: $shard has a manifest: resuming it"
                # shellcheck disable=SC2086 # the flags are words
                exec "$bin" eval --resume "$shard" ${FLEXVLN_EVAL_ARGS:-}
              fi
              # The config as an absolute path: a resume reads it from the manifest.
              c="${FLEXVLN_CONFIG:-configs/reverie_val_unseen_gpt4o_mini_openai.toml}"
              config="$(cd "$(dirname "$c")" && pwd)/$(basename "$c")"
              # shellcheck disable=SC2086
              exec "$bin" eval --config "$config" --shard "$i/$n" --out "$shard" \
                ${FLEXVLN_SELECT:-} ${FLEXVLN_EVAL_ARGS:-}
          volumeMounts: [{name: runs, mountPath: /runs}]
      volumes:
        - {name: runs, persistentVolumeClaim: {claimName: flexvln-runs}}
