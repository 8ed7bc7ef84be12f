# keepoff: two commands (make demo, make test); each bootstraps .venv from nothing.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.keepoff-installed
LAKE ?= $(or $(KEEPOFF_DATA_LAKE),$(CURDIR)/data_lake)
export KEEPOFF_DATA_LAKE := $(LAKE)
ifeq ($(findstring ://,$(LAKE)),)
export DAGSTER_HOME ?= $(LAKE)/dagster_home
INSTANCE_YAML := deploy/dagster.yaml
else  # a lake on an object store: the instance is on PostgreSQL ($$DAGSTER_POSTGRES_URL); only its dagster.yaml is local
export DAGSTER_HOME ?= $(CURDIR)/.dagster_home
INSTANCE_YAML := deploy/dagster.postgres.yaml
endif
# MLflow's telemetry off, as deploy/dagster.yaml turns Dagster's off
export MLFLOW_DISABLE_TELEMETRY ?= true
CLUSTER_DIR ?= /tmp/keepoff-cluster
UI_PORT ?= 3000
MLFLOW_PORT ?= 5000
SEED ?= 0
export UI_PORT MLFLOW_PORT  # the demo's summary and the MLflow links in metadata name these ports

.PHONY: demo test test-ui lint ui mlflow bench study install constraints clean-lake cluster

# Reinstall only when the dependency set changed since the last install (the stamp).
$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -qq -c constraints.txt -e '.[dev]'
	@touch $@

install: $(STAMP)

demo: $(STAMP) dagster-home
	KEEPOFF_DEMO_SEED=$(SEED) $(BIN)/python -m keepoff_dagster.demo

test: $(STAMP) lint
	$(BIN)/python -m pytest -q

# The Dagster UI in headless Chromium (Debian's package, installed here when missing and allowed).
test-ui: $(STAMP)
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && apt-get install -y -qq chromium >/dev/null; } || \
	  echo "test-ui: chromium missing and not installable here; the test will skip"
	$(BIN)/python -m pytest -q -m ui tests/ui

lint: $(STAMP)
	$(BIN)/ruff check keepoff_dagster tests bench experiments

ui: $(STAMP) dagster-home
	$(BIN)/dagster dev -w workspace.yaml -h 127.0.0.1 -p $(UI_PORT)

mlflow: $(STAMP)
	@mkdir -p $(LAKE)/mlflow/artifacts
	$(BIN)/mlflow server --backend-store-uri sqlite:///$(LAKE)/mlflow/mlflow.db \
	  --default-artifact-root $(LAKE)/mlflow/artifacts --host 127.0.0.1 --port $(MLFLOW_PORT)

# The route study: the demo preset's curriculum, three training seeds, on the demo's lake (seed SEED) and on a park
# simulated with STUDY_SEED, which no setting was tuned on; each lake is brought up to date by the demo first.
STUDY_SEED ?= 1
STUDY_LAKE ?= $(CURDIR)/data_lake_seed$(STUDY_SEED)
STUDY_ARGS ?=
study: demo
	@mkdir -p $(STUDY_LAKE)/dagster_home && cp deploy/dagster.yaml $(STUDY_LAKE)/dagster_home/dagster.yaml
	KEEPOFF_DATA_LAKE=$(STUDY_LAKE) DAGSTER_HOME=$(STUDY_LAKE)/dagster_home KEEPOFF_DEMO_SEED=$(STUDY_SEED) \
	  $(BIN)/python -m keepoff_dagster.demo
	$(BIN)/python experiments/route_study.py --lake $(LAKE) --lake $(STUDY_LAKE) $(STUDY_ARGS)

bench: $(STAMP)
	@set -e; for script in bench/*.py; do echo "== $$script"; $(BIN)/python $$script; done

.PHONY: dagster-home
dagster-home:
	@mkdir -p $(DAGSTER_HOME) && cp $(INSTANCE_YAML) $(DAGSTER_HOME)/dagster.yaml

# The cluster's shared services on loopback (S3 API, PostgreSQL, MLflow server): writes $(CLUSTER_DIR)/env.sh to source,
# then `make demo` runs the graph there (README "Scale-out"). Ctrl-C stops them.
cluster: $(STAMP)
	$(BIN)/python -m keepoff_dagster.local_cluster $(CLUSTER_DIR)

# Refresh the pinned set from the current .venv (after changing pyproject.toml on purpose).
constraints:
	$(BIN)/python -m pip freeze --exclude-editable | sed -e 's/+cpu$$//' > constraints.txt
