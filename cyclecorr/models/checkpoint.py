"""Descriptor checkpoints: one ``.safetensors`` file with the model configuration in its metadata.

Format ``cyclecorr-descriptor`` version 1:

* ``model.safetensors``: the ``DescriptorNet`` state dict; its header metadata holds
  ``format``, ``format_version``, ``cyclecorr_version``, ``config`` (JSON), ``extra`` (JSON) and
  ``temperature`` (the softmax temperature the network was trained with; files without it, written
  before it was stored, read as ``DEFAULT_TEMPERATURE`` 0.03).
* ``model.json`` beside it: the same information as readable JSON, for people and tools; loading
  reads only the ``.safetensors`` file.

Loading needs only :mod:`cyclecorr.models` (no training code) and never unpickles anything.
"""

from __future__ import annotations

import json
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from cyclecorr.files import atomic_path, atomic_write_text
from cyclecorr.ops.correspondence import DEFAULT_TEMPERATURE

FORMAT_NAME = "cyclecorr-descriptor"
FORMAT_VERSION = 1
DEFAULT_FILENAME = "model.safetensors"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used: the message names the file and what is wrong."""

    def __init__(self, path: str | Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem


def _check_file(path: Path, what: str) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: {what} not found")
    if not path.is_file():
        raise CheckpointError(path, f"is not a file ({what} expected)")
    if path.stat().st_size == 0:
        raise CheckpointError(path, f"is empty (0 bytes): not a {what}; was it written completely?")


def check_finite(path: str | Path, tensors: Mapping[str, Any]) -> None:
    """:class:`CheckpointError` naming ``path`` and the first tensors holding NaN or infinite
    values: a model with such weights gives NaN descriptors everywhere, so it is never loaded."""
    bad = [k for k, v in tensors.items()
           if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        shown = ", ".join(bad[:3]) + (f" ... ({len(bad)} in all)" if len(bad) > 3 else "")
        raise CheckpointError(path, f"weights with NaN or infinite values ({shown}): the model is broken "
                              "(a diverged training run?); use an earlier checkpoint")


def load_torch_file(path: str | Path, what: str = "torch file") -> Any:
    """``torch.load(path, weights_only=True)`` on CPU, torch's pickle-protocol warnings silenced,
    and every failure a :class:`CheckpointError` naming the file in cyclecorr's words (missing:
    ``FileNotFoundError``): empty, truncated, not a torch file, or a pickle of Python objects or
    code (never unpickled; torch's own advice to retry with ``weights_only=False`` is not passed on)."""
    path = Path(path)
    _check_file(path, what)
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of foreign files
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except EOFError:
        raise CheckpointError(path, f"ends too early (truncated): not a complete {what}") from None
    except RuntimeError as err:  # torch's zip reader: truncated or not a torch file
        first = (str(err).splitlines() or [type(err).__name__])[0].split(". ")[0]
        raise CheckpointError(path, f"is truncated or not a torch checkpoint ({first[:160]})") from None
    except Exception as err:  # noqa: BLE001 - pickle.UnpicklingError and friends from any file content
        text = str(err)
        found = re.search(r"GLOBAL (\S+)", text)
        if found:
            raise CheckpointError(
                path,
                f"holds Python objects or code ({found.group(1)}) that a weights-only load refuses; cyclecorr "
                "never unpickles code from checkpoints: use a checkpoint of tensors only, or model.safetensors",
            ) from None
        detail = next((line.strip() for line in text.splitlines() if line.strip().startswith("Unsupported")),
                      type(err).__name__)
        raise CheckpointError(
            path, f"a weights-only load refuses it ({detail[:120]}): the file is corrupted, not a torch "
            "checkpoint, or a pickle of Python objects (which cyclecorr never unpickles)",
        ) from None
    return ckpt


def read_training_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a Lightning training checkpoint (``.ckpt``) safely and check it holds model weights.

    Loads with ``torch.load(weights_only=True)``: tensors and plain containers only, never code.
    Returns the checkpoint dict. Raises ``FileNotFoundError`` for a missing file and
    :class:`CheckpointError` (a ``ValueError``) naming the file for an empty, truncated or
    corrupted file, a pickle holding other objects or code, or one without ``state_dict`` /
    ``model.*`` tensors.
    """
    path = Path(path)
    ckpt = load_torch_file(path, "training checkpoint")
    if not isinstance(ckpt, Mapping) or not isinstance(ckpt.get("state_dict"), Mapping):
        kind = f"keys {sorted(map(str, ckpt))[:8]}" if isinstance(ckpt, Mapping) else type(ckpt).__name__
        raise CheckpointError(path, f"has no 'state_dict' ({kind}): not a cyclecorr training checkpoint")
    model = {k: v for k, v in ckpt["state_dict"].items() if str(k).startswith("model.")}
    if not model:
        raise CheckpointError(path, "its state_dict holds no model.* weights: not a cyclecorr training checkpoint")
    bad = [k for k, v in model.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(path, f"state_dict entries that are not tensors: {bad[:5]}")
    check_finite(path, model)
    return dict(ckpt)


def _check_safetensors(path: Path) -> None:
    """Open the header and every tensor of a ``.safetensors`` file (CheckpointError if it fails)."""
    from safetensors import safe_open

    _check_file(path, "safetensors file")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # noqa: BLE001 - safetensors raises its own error types
        raise CheckpointError(path, f"not a safetensors file, or truncated ({err})") from None
    if not tensors:
        raise CheckpointError(path, "holds no tensors")
    check_finite(path, tensors)


def check_weights_file(path: str | Path) -> str:
    """Check that ``path`` is a usable start model for training or a model for evaluation.

    Accepts a cyclecorr ``.safetensors`` checkpoint (or its folder), a training ``.ckpt``, or a
    plain ``.safetensors`` state dict; returns which (``"model"``, ``"training"``, ``"state_dict"``).
    Raises ``FileNotFoundError`` or :class:`CheckpointError` naming the file and the problem.
    """
    p = Path(path)
    if p.suffix == ".ckpt":
        read_training_checkpoint(p)
        return "training"
    resolved = _resolve(p, for_writing=False)
    _check_safetensors(resolved)
    if resolved.suffix == ".safetensors" or p.is_dir():
        read_checkpoint_info(resolved)
        return "model"
    return "state_dict"


def check_model_file(path: str | Path) -> dict[str, Any]:
    """Check a cyclecorr model checkpoint (``.safetensors`` or its folder) without building the
    network: header, metadata and that every tensor is present. Returns :func:`read_checkpoint_info`."""
    kind, file = resolve_model_path(path)
    if kind == "ckpt":  # a training checkpoint: loadable, with the network's weights
        ckpt = read_training_checkpoint(file)
        return {"path": str(file), "kind": "training checkpoint", "step": ckpt.get("global_step")}
    info = read_checkpoint_info(file)
    _check_safetensors(Path(info["path"]))
    return info


def load_network_weights(path: str | Path) -> dict[str, torch.Tensor]:
    """The network weights in ``path`` (as :func:`check_weights_file` accepts), without the
    ``model.`` prefix of training checkpoints; errors as there."""
    p = Path(path)
    kind = check_weights_file(p)
    if kind == "training":
        state = read_training_checkpoint(p)["state_dict"]
        return {k[len("model.") :]: v for k, v in state.items() if k.startswith("model.")}
    if kind == "model":
        return load_model(p).state_dict()
    from safetensors.torch import load_file

    state = load_file(str(p))
    check_finite(p, state)
    return state


def _temperature(value: Any, path: Path) -> float:
    """``value`` as a softmax temperature (finite, > 0); ``ValueError`` naming ``path`` otherwise."""
    try:
        t = float(value)
    except (TypeError, ValueError):
        t = float("nan")
    if not (t > 0 and t < float("inf")):
        raise ValueError(f"{path}: the temperature must be a positive number, got {value!r}")
    return t


def _version() -> str:
    from cyclecorr import __version__

    return __version__


def _resolve(path: str | Path, for_writing: bool) -> Path:
    path = Path(path)
    if path.is_dir() or (for_writing and path.suffix == ""):
        return path / DEFAULT_FILENAME
    return path


def save_model(model: torch.nn.Module, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Write ``model`` (a ``DescriptorNet``) to ``path`` and its config to ``path.with_suffix('.json')``.

    Args:
        model: the network; its ``config`` must rebuild it.
        path: a ``.safetensors`` file, or a directory (``model.safetensors`` is written inside,
            the directory is created when needed).
        extra: JSON-serialisable information to keep alongside (training step, loss, ...).

    Returns:
        The path of the written ``.safetensors`` file.
    """
    from safetensors.torch import save_file

    model = getattr(model, "_orig_mod", model)  # torch.compile wraps the module; save the original
    config = getattr(model, "config", None)
    if not isinstance(config, Mapping):
        raise TypeError(f"save_model: {type(model).__name__} has no config dict; expected a DescriptorNet")
    path = _resolve(path, for_writing=True)
    if path.suffix != ".safetensors":
        raise ValueError(f"save_model: {path}: the file name must end in .safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    info = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "cyclecorr_version": _version(),
        "config": dict(config),
        "extra": dict(extra or {}),
        "temperature": _temperature(getattr(model, "temperature", DEFAULT_TEMPERATURE), path),
    }
    metadata = {
        "format": FORMAT_NAME,
        "format_version": str(FORMAT_VERSION),
        "cyclecorr_version": info["cyclecorr_version"],
        "config": json.dumps(info["config"], sort_keys=True),
        "extra": json.dumps(info["extra"], sort_keys=True),
        "temperature": repr(info["temperature"]),
    }
    # clone: safetensors refuses tensors that share storage, and wants contiguous CPU memory.
    tensors = {k: v.detach().to("cpu").contiguous().clone() for k, v in model.state_dict().items()}
    # Atomic: a kill leaves the previous file whole (and at most a hidden .NAME.tmp beside it).
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
    atomic_write_text(path.with_suffix(".json"), json.dumps(info, indent=2, sort_keys=True) + "\n")
    return path


def read_checkpoint_info(path: str | Path) -> dict[str, Any]:
    """Read and check the metadata of a checkpoint without loading its tensors.

    Returns ``{"format", "format_version", "cyclecorr_version", "config", "extra", "temperature",
    "path"}`` (``temperature``: ``DEFAULT_TEMPERATURE`` for a file that stores none).
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` (naming the file) for
    anything that is not a cyclecorr descriptor checkpoint.
    """
    from safetensors import safe_open

    path = _resolve(path, for_writing=False)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    if path.suffix == ".ckpt":
        raise CheckpointError(
            path, "is a training checkpoint (.ckpt); models are loaded from the model.safetensors file "
            "written beside it in the run folder"
        )
    if path.stat().st_size == 0:
        raise CheckpointError(path, "is empty (0 bytes): not a cyclecorr checkpoint; was it written completely?")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata()
    except Exception as e:  # noqa: BLE001 - safetensors raises its own error types
        raise CheckpointError(path, f"not a safetensors file, or truncated ({type(e).__name__}: {e})") from None
    if not metadata or "format" not in metadata:
        raise CheckpointError(
            path, "safetensors file without cyclecorr metadata (no 'format' entry); "
            f"it is not a {FORMAT_NAME} checkpoint written by cyclecorr.models.save_model"
        )
    if metadata["format"] != FORMAT_NAME:
        raise ValueError(f"{path}: format is {metadata['format']!r}, expected {FORMAT_NAME!r}")
    try:
        version = int(metadata.get("format_version", ""))
    except ValueError as e:
        raise ValueError(f"{path}: bad format_version {metadata.get('format_version')!r}") from e
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{path}: format version {version} is newer than this cyclecorr ({_version()}) reads "
            f"(<= {FORMAT_VERSION}); upgrade cyclecorr"
        )
    try:
        config = json.loads(metadata["config"])
        extra = json.loads(metadata.get("extra", "{}"))
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: missing or invalid 'config' JSON in the metadata ({e})") from e
    if not isinstance(config, dict):
        raise ValueError(f"{path}: 'config' in the metadata is not a JSON object")
    return {
        "format": metadata["format"],
        "format_version": version,
        "cyclecorr_version": metadata.get("cyclecorr_version"),
        "config": config,
        "extra": extra,
        "temperature": _temperature(metadata.get("temperature", DEFAULT_TEMPERATURE), path),
        "path": str(path),
    }


def load_model(path: str | Path, map_location: str | torch.device = "cpu"):
    """Load a ``DescriptorNet`` saved by :func:`save_model`, in eval mode.

    Args:
        path: the ``.safetensors`` file, or a directory holding ``model.safetensors``.
        map_location: device for the model.

    The network is rebuilt from the stored config with ``pretrained=False`` and every tensor must
    match (strict): missing, unexpected or mis-shaped tensors raise ``ValueError``.
    """
    from safetensors.torch import load_file

    info = read_checkpoint_info(path)
    path = Path(info["path"])
    try:
        state = load_file(str(path), device="cpu")
    except Exception as e:  # noqa: BLE001 - a header that reads but tensor data that does not
        raise CheckpointError(path, f"tensor data cannot be read ({type(e).__name__}: {e})") from None
    check_finite(path, state)
    return _build_with_weights(path, info["config"], state, map_location, info["temperature"])


def _build_with_weights(path: Path, config: Mapping[str, Any], state: dict[str, torch.Tensor],
                        map_location: str | torch.device, temperature: float = DEFAULT_TEMPERATURE):
    """The ``DescriptorNet`` of ``config`` with exactly the tensors ``state`` (errors name ``path``)
    and the softmax ``temperature`` it was trained with."""
    from cyclecorr.models.descriptor import DescriptorNet
    from cyclecorr.models.weights import load_strict

    try:
        model = DescriptorNet(dict(config), pretrained=False)
    except Exception as e:  # noqa: BLE001 - bad config in a file
        raise ValueError(f"{path}: cannot build the model from its config {config} ({e})") from e
    load_strict(model, state, f"{path} (model config {dict(config).get('backbone')})", error=ValueError)
    model.temperature = float(temperature)
    return model.to(map_location).eval()


# ----------------------------------------------------------------------------------------------
# Any model path a command takes: a model file, a run folder, or a training checkpoint.

MODEL_PATH_HELP = "model.safetensors, a training run folder (holding model.safetensors), or a training .ckpt"
RUN_CHECKPOINT = Path("checkpoints") / "last.ckpt"


def resolve_model_path(path: str | Path) -> tuple[str, Path]:
    """Which file a model path names, and of what kind.

    * a ``.ckpt`` file -> ``("ckpt", path)`` (a Lightning training checkpoint);
    * a ``.safetensors`` file -> ``("safetensors", path)``;
    * a folder holding ``model.safetensors`` -> that file (a training run folder, or a folder a
      model was saved to); a run folder without it (training still running, killed before the
      first export) -> its ``checkpoints/last.ckpt``.

    Raises ``FileNotFoundError`` naming what was looked for.
    """
    path = Path(path)
    if path.is_dir():
        if (path / DEFAULT_FILENAME).is_file():
            return "safetensors", path / DEFAULT_FILENAME
        if (path / RUN_CHECKPOINT).is_file():
            return "ckpt", path / RUN_CHECKPOINT
        raise FileNotFoundError(f"{path}: folder without {DEFAULT_FILENAME} (or {RUN_CHECKPOINT}); expected a training run folder")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: model not found (expected {MODEL_PATH_HELP})")
    return ("ckpt" if path.suffix == ".ckpt" else "safetensors"), path


def model_name(path: str | Path) -> str:
    """A short readable name for the model at ``path``: the run folder's name.

    ``runs/ccl/model.safetensors``, ``runs/ccl`` and ``runs/ccl/checkpoints/last.ckpt`` are all
    ``"ccl"``; a file with any other name is named by its stem (``best.safetensors`` -> ``"best"``).
    """
    path = Path(path)
    if path.is_dir() or path.suffix == "":
        return path.resolve().name or str(path)
    if path.name == DEFAULT_FILENAME:
        return path.resolve().parent.name or path.stem
    if path.suffix == ".ckpt" and path.parent.name == "checkpoints":
        return path.resolve().parent.parent.name or path.stem
    return path.stem


def _training_checkpoint_model(path: Path, map_location: str | torch.device):
    """A ``DescriptorNet`` from a Lightning checkpoint of ``cyclecorr train``: ``hyper_parameters
    ["conf"]["model"]`` rebuilds the network, the ``state_dict`` entries ``model.*`` are its weights."""
    ckpt = read_training_checkpoint(path)  # weights_only=True; clear errors naming the file
    hyper = ckpt.get("hyper_parameters") if isinstance(ckpt.get("hyper_parameters"), dict) else {}
    conf = hyper.get("conf") if isinstance(hyper.get("conf"), dict) else {}
    model_conf = conf.get("model") if isinstance(conf.get("model"), dict) else None
    if model_conf is None or "backbone" not in model_conf:
        raise ValueError(f"{path}: checkpoint without hyper_parameters conf.model; was it written by cyclecorr train?")
    config = {k: model_conf[k] for k in ("backbone", "dim", "head", "backbone_options") if k in model_conf}
    state = {k[len("model."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("model.")}
    if not state:
        raise ValueError(f"{path}: the checkpoint's state_dict has no 'model.*' entries")
    loss = conf.get("loss") if isinstance(conf.get("loss"), dict) else {}
    temperature = _temperature(loss.get("temperature", DEFAULT_TEMPERATURE), path)
    return _build_with_weights(path, config, state, map_location, temperature)


def stored_model_config(path: str | Path) -> dict[str, Any] | None:
    """The network configuration saved with the model at ``path`` (``backbone``, ``dim``,
    ``head``, ...), read without building it: a cyclecorr ``.safetensors`` file's metadata, or a
    training ``.ckpt``'s ``hyper_parameters["conf"]["model"]``; ``None`` for a file that stores none
    (a plain state dict). Errors as :func:`check_weights_file`."""
    kind, file = resolve_model_path(path)
    if kind == "ckpt":
        hyper = read_training_checkpoint(file).get("hyper_parameters")
        conf = hyper.get("conf") if isinstance(hyper, Mapping) else None
        model = conf.get("model") if isinstance(conf, Mapping) else None
        return dict(model) if isinstance(model, Mapping) else None
    try:
        return read_checkpoint_info(file)["config"]
    except CheckpointError:
        _check_safetensors(file)  # a plain state dict has no cyclecorr metadata; anything else is an error
        return None


def load_any(path: str | Path, map_location: str | torch.device = "cpu"):
    """Load a ``DescriptorNet`` in eval mode from any model path a command takes.

    Args:
        path: a ``model.safetensors`` (:func:`save_model`), a training run folder holding one
            (or, before the first export, ``checkpoints/last.ckpt``), or a training ``.ckpt``
            (a Lightning checkpoint of ``cyclecorr train``: ``state_dict`` entries ``model.*`` and
            ``hyper_parameters["conf"]``; read with ``torch.load(weights_only=True)``, so nothing
            but tensors and plain data is unpickled).
        map_location: device for the model.

    Raises ``FileNotFoundError`` for a missing path and ``ValueError`` naming the file for
    anything that is not a cyclecorr model.
    """
    kind, file = resolve_model_path(path)
    if kind == "ckpt":
        return _training_checkpoint_model(file, map_location)
    return load_model(file, map_location=map_location)
