"""Model files: a torch state_dict plus a plain config, read with weights_only=True."""

from __future__ import annotations

import os
import pickle
from typing import Any

from keepoff_dagster.formats.errors import BadDataError


def load_model_file(path: str | os.PathLike[str], config_key: str, kind: str) -> dict[str, Any]:
    """Read a model file (no pickled code runs); BadDataError names it when it is not a `kind` model.

    `config_key` is the section of the config only that kind of model has ("unet", "cnn"), so a
    route model given where a terrain classifier is expected is named as such, not a KeyError.
    """
    import torch  # here, so the readers of the sensor formats stay free of torch

    try:
        artifact = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as error:
        raise BadDataError(path, "no such model file") from error
    except IsADirectoryError as error:
        raise BadDataError(path, "a folder, not a model file") from error
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, UnicodeDecodeError) as error:
        raise BadDataError(path, f"not a torch model file ({type(error).__name__})") from error
    config = artifact.get("config") if isinstance(artifact, dict) else None
    if not isinstance(config, dict) or not isinstance(artifact.get("state_dict"), dict) or config_key not in config:
        raise BadDataError(path, f"a torch file, but not a keepoff {kind} (no state_dict and {config_key!r} config)")
    return artifact
