"""The code MLflow runs to build a logged keepoff network ("models from code": nothing pickled is loaded)."""

import mlflow

from keepoff_dagster.resources.mlflow_networks import StateDictModel

mlflow.models.set_model(StateDictModel())
