# Run config for the k8s job executor (KEEPOFF_EXECUTOR=k8s; dagster-k8s, pip install -e '.[deploy]').
# Each step runs in its own pod from this image; the training assets add their own GPU requests
# through their dagster-k8s/config op tags. Set the gpu_training pool's limit with
# `dagster instance concurrency set gpu_training 2` (or in dagster.yaml).
execution:
  config:
    job_namespace: keepoff
    image_pull_policy: IfNotPresent
    env_vars:
      - KEEPOFF_DATA_LAKE          # e.g. a mounted bucket: /mnt/keepoff-lake
      - DAGSTER_POSTGRES_URL
    max_concurrent: 8
