# A Postgres-backed Dagster instance (dagster-postgres: pip install -e '.[deploy]').
# Copy into $DAGSTER_HOME/dagster.yaml on the webserver, the daemon and every run worker.
# SQLAlchemy 2.1 maps postgresql:// to psycopg 3; dagster-postgres ships psycopg2, hence the driver in the URL.
storage:
  postgres:
    postgres_url:
      env: DAGSTER_POSTGRES_URL   # e.g. postgresql+psycopg2://dagster:secret@postgres:5432/dagster
concurrency:
  pools:
    default_limit: 4
    granularity: op
run_coordinator:
  module: dagster.core.run_coordinator
  class: QueuedRunCoordinator
telemetry:
  enabled: false
# Steps run in pods that share no disk, so a step's captured stdout is not kept on one (dagster-aws's
# S3ComputeLogManager would keep it in the bucket); the structured event log is in Postgres either way.
compute_logs:
  module: dagster._core.storage.noop_compute_log_manager
  class: NoOpComputeLogManager
