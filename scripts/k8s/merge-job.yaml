# Merge the shards of scripts/k8s/eval-indexed-job.yaml (docs/sweeps-and-sharding.md, "Slurm
# and Kubernetes"). Kubernetes has no dependencies between Jobs: apply this once the Indexed
# Job is complete,
#
#   kubectl wait --for=condition=complete job/flexvln-eval --timeout=24h
#   kubectl apply -f scripts/k8s/merge-job.yaml
#
# It merges $FLEXVLN_OUT/shard-0 .. shard-(N-1) into $FLEXVLN_OUT/merged with `flexvln merge`
# and fails, writing no merged/, when an episode is in no shard or ended with a fatal error;
# an existing merged/ is never overwritten. Environment: FLEXVLN_OUT, FLEXVLN_SHARD_COUNT,
# FLEXVLN_BIN and FLEXVLN_DATA as in the Indexed Job.
apiVersion: batch/v1
kind: Job
metadata:
  name: flexvln-merge
spec:
  backoffLimit: 0
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: your-registry/flexvln:latest
          env:
            - {name: FLEXVLN_OUT, value: /runs/flexvln-eval}
            - {name: FLEXVLN_SHARD_COUNT, value: "4"}
            - {name: FLEXVLN_BIN, value: flexvln}
            - {name: FLEXVLN_DATA, value: /runs/data}
          command:
            - /bin/sh
            - -c
            - |
              set -eu
              out="${FLEXVLN_OUT:-/runs/flexvln-eval}"
              n="${FLEXVLN_SHARD_COUNT:-4}"
              bin="${FLEXVLN_BIN:-flexvln}"
              [ ! -e "$out/merged" ] || { echo "merge: $out/merged exists" >&2; exit 1; }
              set --
              i=0
              while [ "$i" -lt "$n" ]; do set -- "$@" "$out/shard-$i"; i=$((i + 1)); done
              staging="$out/.merging-$(hostname)"
              rm -rf "$staging"
              "$bin" merge "$@" --out "$staging"
              grep -q '"missing_episodes": \[\]' "$staging/manifest.json" \
                || { echo "merge: episodes are in no shard (see $staging/manifest.json)" >&2; exit 1; }
              if grep -q '"end_reason":"fatal"' "$staging/episodes.jsonl"; then
                echo "merge: episodes ended with a fatal error (see $staging/episodes.jsonl)" >&2; exit 1
              fi
              mv "$staging" "$out/merged"
              cat "$out/merged/metrics.json"
          volumeMounts: [{name: runs, mountPath: /runs}]
      volumes:
        - {name: runs, persistentVolumeClaim: {claimName: flexvln-runs}}
