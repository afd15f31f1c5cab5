"""What can be named where: evaluation methods, dataset formats, backbones, training presets, losses,
training data kinds.

``listings(kinds)`` gathers ``{kind: {name: one-line description}}`` from the registries the
library already has (``cyclecorr.eval.methods``, ``cyclecorr.eval.datasets.FORMATS``,
``cyclecorr.models.list_backbones``, ``cyclecorr.train.config.PRESETS``, ``cyclecorr.losses.LOSSES``,
``cyclecorr.train.datasets.DATA_KINDS``); ``cyclecorr list`` prints them.

Not to be confused with :mod:`cyclecorr.names`, the lowest layer's ``Registry`` class those tables
are made of; this module only reads the tables (and sits high, above ``train``, to reach them all).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

KINDS = ("methods", "formats", "backbones", "presets", "losses", "kinds")


def _first_line(obj: object) -> str:
    doc = (getattr(obj, "__doc__", None) or "").strip()
    return doc.split("\n\n")[0].replace("\n", " ").strip()


def list_method_names() -> dict[str, str]:
    """``cyclecorr evaluate --method`` names (and the model-path form)."""
    from cyclecorr.eval.methods import describe_methods

    return describe_methods()


def list_formats() -> dict[str, str]:
    """``cyclecorr evaluate --format`` names with their loader."""
    from cyclecorr.eval.datasets import FORMATS

    return {name: f"{FORMAT_TEXT.get(name, '')} ({module}.{cls})".strip() for name, (module, cls, _) in FORMATS.items()}


FORMAT_TEXT = {
    "coco": "COCO keypoints JSON (CVAT, Label Studio, cyclecorr sim benchmark)",
    "hpatches": "HPatches sequence folders (1.ppm..6.ppm, H_1_k)",
    "oxford": "Oxford affine sequences (img1..img6, H1tokp)",
    "pairs": "an index of image pairs with x1 y1 x2 y2 correspondence files",
    "rgbd": "7-Scenes / TUM style RGB-D frames, correspondences by depth reprojection",
}
LOSS_TEXT = {
    "identical": "identical view: a point's own augmented copy is the target (no cycle)",
    "cycle": "the Cycle-Correspondence Loss: A -> B -> A^ through the expected descriptor",
    "cycle+identical": "CCL plus weight_identical times the identical-view loss",
    "distributional": "supervised: given correspondences (RGB-D, collage, pair lists)",
}


def list_backbone_names() -> dict[str, str]:
    """``--backbone`` / ``model.backbone`` names (plus ``timm:<name>`` for any timm model)."""
    from cyclecorr.models import backbones

    out = {name: _first_line(backbones._REGISTRY[name]) for name in backbones.list_backbones()}
    out["timm:<name>"] = "any timm model, its features fused to stride 8"
    return out


def list_presets() -> dict[str, str]:
    """``cyclecorr train --config`` presets (layer them: ``--config cpu --config fixed-camera``)."""
    from cyclecorr.train.config import CONFIG_DIR, PRESETS

    out = {}
    for name in PRESETS:
        path = CONFIG_DIR / f"{name}.yaml"
        lines = []
        if path.is_file():
            for line in path.read_text().splitlines():
                if not line.startswith("#"):
                    break
                lines.append(line.lstrip("#").strip())
        text = " ".join(lines)
        out[name] = (text.split(". ")[0].rstrip(".") + ".") if text else str(path)
    return out


def list_losses() -> dict[str, str]:
    """``cyclecorr train --loss`` names."""
    from cyclecorr.losses import LOSSES

    return {name: LOSS_TEXT.get(name) or _first_line(cls) for name, cls in LOSSES.items()}


def list_data_kinds() -> dict[str, str]:
    """``cyclecorr train --kind`` / ``data.kind`` names."""
    from cyclecorr.train.datasets import DATA_KINDS

    return {name: kind.description or _first_line(kind.build) for name, kind in DATA_KINDS.items()}


LISTERS: dict[str, Callable[[], dict[str, str]]] = {
    "methods": list_method_names,
    "formats": list_formats,
    "backbones": list_backbone_names,
    "presets": list_presets,
    "losses": list_losses,
    "kinds": list_data_kinds,
}


def listings(kinds: Sequence[str] | None = None) -> dict[str, dict[str, str]]:
    """``{kind: {name: description}}`` for ``kinds`` (default: all of ``KINDS``)."""
    kinds = list(kinds or KINDS)
    unknown = [k for k in kinds if k not in LISTERS]
    if unknown:
        raise ValueError(f"unknown list {', '.join(unknown)}; choose from {', '.join(KINDS)}")
    return {kind: LISTERS[kind]() for kind in kinds}


def format_listing(kinds: Sequence[str] | None = None) -> str:
    """The listings as text: a heading per kind, then ``  name  description`` lines."""
    blocks = []
    for kind, entries in listings(kinds).items():
        width = max((len(n) for n in entries), default=0)
        lines = [f"{kind}:"] + [f"  {name:<{width}}  {text}".rstrip() for name, text in entries.items()]
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)
