"""Weight files and strict loading: read a state dict safely, compare it with a module, load it
strictly with an error that names every difference (backbones and checkpoints use these)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn


def read_weights_file(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a state dict from ``.safetensors`` or a ``torch.save`` file (never unpickling code).

    A checkpoint dictionary holding the weights under ``state_dict`` or ``model`` is unwrapped.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    if path.suffix != ".safetensors":
        from cyclecorr.models.checkpoint import load_torch_file

        sd = load_torch_file(path, "weights file")  # a pickle of code: cyclecorr's line, not torch's advice
    else:
        try:
            from safetensors.torch import load_file

            sd = load_file(str(path), device="cpu")
        except Exception as e:  # noqa: BLE001 - re-raised with the file name
            raise ValueError(f"{path}: cannot read weights ({type(e).__name__}: {e})") from e
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise ValueError(f"{path}: not a state dict (a mapping of names to tensors)")
    from cyclecorr.models.checkpoint import check_finite

    check_finite(path, sd)
    return sd


def state_dict_differences(
    own: dict[str, torch.Tensor], other: dict[str, torch.Tensor]
) -> tuple[list[str], list[str], list[str]]:
    """Keys of ``own`` missing from ``other``, keys of ``other`` not in ``own``, and
    ``"key: file (shape) vs model (shape)"`` for shared keys whose shapes differ (all sorted)."""
    missing = sorted(set(own) - set(other))
    unexpected = sorted(set(other) - set(own))
    shapes = sorted(
        f"{k}: file {tuple(other[k].shape)} vs model {tuple(own[k].shape)}"
        for k in set(own) & set(other)
        if own[k].shape != other[k].shape
    )
    return missing, unexpected, shapes


def short_list(keys: list[str], limit: int = 8) -> str:
    """The first ``limit`` keys, comma-separated, with the total when there are more."""
    return ", ".join(keys[:limit]) + (f" ... ({len(keys)} in all)" if len(keys) > limit else "")


def load_strict(module: nn.Module, state_dict: dict[str, torch.Tensor], source: str,
                error: type[Exception] = RuntimeError) -> None:
    """``load_state_dict(strict=True)`` with an ``error`` that lists every missing / unexpected /
    mis-shaped key (``missing tensors (N): ...``, ``unexpected tensors (N): ...``,
    ``tensors of other shapes (N): ...``)."""
    missing, unexpected, shapes = state_dict_differences(module.state_dict(), state_dict)
    if missing or unexpected or shapes:
        parts = [f"missing tensors ({len(missing)}): {short_list(missing)}" if missing else "",
                 f"unexpected tensors ({len(unexpected)}): {short_list(unexpected)}" if unexpected else "",
                 f"tensors of other shapes ({len(shapes)}): {short_list(shapes)}" if shapes else ""]
        raise error(f"{source}: weights do not fit {type(module).__name__}; " + "; ".join(p for p in parts if p))
    module.load_state_dict(state_dict, strict=True)
