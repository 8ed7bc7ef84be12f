# The local Dagster instance (copied into $DAGSTER_HOME = data_lake/dagster_home by make).
# SQLite storage under DAGSTER_HOME is the default; see README "Scaling out" for Postgres.
telemetry:
  enabled: false
