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
# and its tracking server's job runner (GenAI jobs keepoff never runs), whose queue consumers poll at 1.3 cores when idle
export MLFLOW_SERVER_ENABLE_JOB_EXECUTION ?= false
CLUSTER_DIR ?= /tmp/keepoff-cluster
UI_PORT ?= 3000
MLFLOW_PORT ?= 5000
SEED ?= 0
# Python caches the bytecode of what it imports (uv installs none): with PYTHONDONTWRITEBYTECODE set, as on this
# machine, every process of the tests and the demo would compile dagster, mlflow and torch again.
unexport PYTHONDONTWRITEBYTECODE
export UI_PORT MLFLOW_PORT  # the demo's summary and the MLflow links in metadata name these ports

.PHONY: demo test test-ui lint ui mlflow bench study install constraints clean-lake cluster

# Reinstall only when the dependency set changed since the last install (the stamp). uv installs the pinned set
# (constraints.txt) in seconds where pip takes minutes; it is bootstrapped into the venv by pip, and finds the torch CPU
# wheel where pip's configuration does (find-links: this machine's disk), so no CUDA build is pulled.
UV_VERSION := 0.13.15
TORCH_WHEELS ?= $(or $(PIP_FIND_LINKS),$(shell $(PYTHON) -m pip config get global.find-links 2>/dev/null))
$(STAMP): pyproject.toml constraints.txt
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@test -x $(BIN)/uv || $(BIN)/python -m pip install -qq uv==$(UV_VERSION)
	VIRTUAL_ENV=$(CURDIR)/$(VENV) $(BIN)/uv pip install -q --python $(BIN)/python -c constraints.txt \
	  $(addprefix --find-links ,$(TORCH_WHEELS)) -e '.[dev]'
	@touch $@

install: $(STAMP)

demo: $(STAMP) dagster-home
	KEEPOFF_DEMO_SEED=$(SEED) $(BIN)/python -m keepoff_dagster.demo

# Both cores: one xdist worker a core, each module's tests on one worker (they share module fixtures), torch at one
# thread a worker; the 15 slowest tests printed, to see what broke the suite's budget (docs/testing.md).
TEST_WORKERS ?= auto
TEST_DURATIONS ?= 15
test: $(STAMP) lint
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile --no-loadscope-reorder --durations=$(TEST_DURATIONS)

# The Dagster UI in headless Chromium (Debian's package, installed here when missing and allowed).
test-ui: $(STAMP)
	@command -v chromium >/dev/null || { [ "$$(id -u)" = 0 ] && apt-get install -y -qq chromium >/dev/null; } || \
	  echo "test-ui: chromium missing and not installable here; the test will skip"
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -p no:xdist -m ui tests/ui --durations=5

lint: $(STAMP)
	$(BIN)/ruff check keepoff_dagster tests bench research deploy

ui: $(STAMP) dagster-home
	$(BIN)/dagster dev -w workspace.yaml -h 127.0.0.1 -p $(UI_PORT)

# One server process: a local UI has one user, and each of uvicorn's default four workers imports MLflow (6 s of CPU, 260 MB).
mlflow: $(STAMP)
	@mkdir -p $(LAKE)/mlflow/artifacts
	$(BIN)/mlflow server --backend-store-uri sqlite:///$(LAKE)/mlflow/mlflow.db \
	  --default-artifact-root $(LAKE)/mlflow/artifacts --host 127.0.0.1 --port $(MLFLOW_PORT) --workers 1

# The route study: the demo preset's curriculum, three training seeds, on the demo's lake (seed SEED) and on a park
# simulated with STUDY_SEED, which no setting was tuned on; each lake is brought up to date by the demo first.
STUDY_SEED ?= 1
STUDY_LAKE ?= $(CURDIR)/data_lake_seed$(STUDY_SEED)
STUDY_ARGS ?=
study: demo
	@mkdir -p $(STUDY_LAKE)/dagster_home && cp deploy/dagster.yaml $(STUDY_LAKE)/dagster_home/dagster.yaml
	KEEPOFF_DATA_LAKE=$(STUDY_LAKE) DAGSTER_HOME=$(STUDY_LAKE)/dagster_home KEEPOFF_DEMO_SEED=$(STUDY_SEED) \
	  $(BIN)/python -m keepoff_dagster.demo
	$(BIN)/python research/route_study.py --lake $(LAKE) --lake $(STUDY_LAKE) $(STUDY_ARGS)

# The benchmarks also time ONNX Runtime beside the product's OpenVINO (the `bench` extra), installed here only.
bench: $(STAMP)
	VIRTUAL_ENV=$(CURDIR)/$(VENV) $(BIN)/uv pip install -q --python $(BIN)/python -c constraints.txt -e '.[dev,bench]'
	@set -e; for script in $(filter-out bench/timing.py,$(wildcard bench/*.py)); do echo "== $$script"; $(BIN)/python $$script; done

.PHONY: dagster-home
dagster-home:
	@mkdir -p $(DAGSTER_HOME) && cp $(INSTANCE_YAML) $(DAGSTER_HOME)/dagster.yaml

# The cluster's shared services on loopback (S3 API, PostgreSQL, MLflow server): writes $(CLUSTER_DIR)/env.sh to source,
# then `make demo` runs the graph there (README "Scale-out"). Ctrl-C stops them.
cluster: $(STAMP)
	$(BIN)/python deploy/local_cluster.py $(CLUSTER_DIR)

# Refresh the pinned set from the current .venv (after changing pyproject.toml on purpose).
constraints:
	$(BIN)/python -m pip freeze --exclude-editable | sed -e 's/+cpu$$//' > constraints.txt
