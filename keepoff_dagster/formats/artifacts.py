"""Model files: a torch state_dict plus a plain config, read with weights_only=True."""

from __future__ import annotations

import os
import warnings
from typing import Any

from keepoff_dagster.formats.errors import BadDataError


def load_model_file(path: str | os.PathLike[str], config_key: str, kind: str) -> dict[str, Any]:
    """Read a model file (no pickled code runs); BadDataError names it when it is not a `kind` model.

    `config_key` is the section of the config only that kind of model has ("unet", "cnn"), so a
    route model given where a terrain classifier is expected is named as such, not a KeyError.
    """
    import torch  # here, so the readers of the sensor formats stay free of torch

    try:
        with warnings.catch_warnings():  # torch's notes on odd bytes (an old pickle protocol): what is wrong is said below
            warnings.simplefilter("ignore", UserWarning)
            artifact = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError as error:
        raise BadDataError(path, "no such model file") from error
    except IsADirectoryError as error:
        raise BadDataError(path, "a folder, not a model file") from error
    except OSError:  # unreadable (permissions, a full disk's read error): the CLI names the path and the reason
        raise
    except Exception as error:  # the weights-only unpickler raises whatever the bytes lead it to (IndexError, KeyError, ...)
        raise BadDataError(path, f"not a torch model file ({type(error).__name__})") from error
    config = artifact.get("config") if isinstance(artifact, dict) else None
    if not isinstance(config, dict) or not isinstance(artifact.get("state_dict"), dict) or config_key not in config:
        raise BadDataError(path, f"a torch file, but not a keepoff {kind} (no state_dict and {config_key!r} config)")
    return artifact


def check_field(path: str | os.PathLike[str], name: str, value: Any, kind: type | tuple[type, ...], ok, expected: str) -> None:
    """BadDataError naming the model file and the config field unless `value` is a `kind` (never a bool) for which `ok`
    holds; `expected` says what would be right."""
    if isinstance(value, bool) or not isinstance(value, kind) or not ok(value):
        shown = "missing" if value is None else f"{value!r}"
        raise BadDataError(path, f"config field {name} is {shown}: expected {expected}")


def check_weights(path: str | os.PathLike[str], state_dict: dict[str, Any], needed: dict[str, Any]) -> None:
    """BadDataError naming the file and the tensor unless `state_dict` holds exactly the tensors, of the shapes, that the
    network its config describes needs (`needed`, that network's state_dict), all of them finite."""
    import torch

    for name, tensor in needed.items():
        if name not in state_dict:
            raise BadDataError(path, f"state_dict has no {name}, which the network its config describes needs")
        found = state_dict[name]
        if not isinstance(found, torch.Tensor) or tuple(found.shape) != tuple(tensor.shape):
            shape = tuple(found.shape) if isinstance(found, torch.Tensor) else type(found).__name__
            raise BadDataError(path, f"state_dict {name} is {shape}, but its config's network needs {tuple(tensor.shape)}")
        if found.is_floating_point() and not bool(torch.isfinite(found).all()):
            bad = int((~torch.isfinite(found)).sum())
            raise BadDataError(path, f"state_dict {name} holds {bad} non-finite weights (NaN or inf)")
    extra = sorted(set(state_dict) - set(needed))
    if extra:
        raise BadDataError(path, f"state_dict holds {extra[0]}, which the network its config describes has not")


def check_known(path: str | os.PathLike[str], section: str, values: dict[str, Any], known: set[str]) -> None:
    """BadDataError naming the file and the first field of a config section that is none of `known`."""
    unknown = sorted(set(values) - known)
    if unknown:
        name = unknown[0]
        raise BadDataError(
            path, f"config field {section}.{name} is {values[name]!r}: not a {section} setting ({', '.join(sorted(known))})"
        )
