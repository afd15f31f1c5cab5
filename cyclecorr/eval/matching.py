"""Run one method on one evaluation dataset: descriptors once per image, nearest neighbours, errors.

For every pair, the descriptors of the source image are sampled at the query points
(``cyclecorr.ops.correspondence.sample_descriptors``, bilinear) and each is matched to the most
similar pixel (cosine similarity) of the whole target descriptor image
(``cyclecorr.ops.correspondence.argmax_match``), all queries of a pair in one call. Predictions
are mapped back to the dataset's pixels, where the errors are measured.

**Descriptors once per image.** Images are visited once, in dataset order. At each image the
method runs once: its query descriptors are sampled for every pair it is the source of (kept,
they are small), and every pair it is the target of whose source was already visited is matched
at once. Only a pair whose target comes *before* its source needs an earlier descriptor image:
those come from a cache bounded in bytes (LRU, ``cache_bytes``); a descriptor image that had to
be evicted is recomputed, and ``timing["describe_calls"]`` shows it. Datasets list sources before
their targets where they can (homography sequences do), so there nothing waits in the cache.

**Strided methods** (those with ``describe_coarse``: trained checkpoints, ImageNet backbones,
DINOv2, XFeat) are matched against their full-resolution descriptor image without building it: the
full-resolution map is the bilinear upsampling of the coarse one, re-normalised, so its
similarities are the upsampled coarse similarities divided by a per-pixel norm. ``search`` picks
how: ``"coarse_to_fine"`` (default; ``cyclecorr.ops.coarse_to_fine``: bounds per stride cell,
exact values only where the best pixel can be), ``"implicit"`` (every pixel,
``argmax_match_upsampled``) or ``"explicit"`` (builds the full map, ``argmax_match``). All three
give the same matches up to floating-point ties; they differ in time.

**Resize.** ``resize=N`` runs the method on images whose long side is ``N`` pixels (OpenCV area
interpolation); query points are scaled into it and predictions scaled back
(``x_orig = (x + 0.5) / s - 0.5``), so errors stay in the dataset's pixels.
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from cyclecorr.cache import LRUCache
from cyclecorr.conf import merge_conf
from cyclecorr.data.images import long_side_size, resize_long_side
from cyclecorr.eval.datasets.base import EvalDataset, SkipLog, image_read_errors
from cyclecorr.eval.methods import is_dense
from cyclecorr.eval.metrics import pixel_errors, summarize
from cyclecorr.ops.coarse_to_fine import CellBounds, argmax_match_coarse_to_fine, cell_bounds
from cyclecorr.ops.correspondence import argmax_match, argmax_match_upsampled, sample_descriptors

SEARCHES = ("coarse_to_fine", "implicit", "explicit")

default_conf = {
    "resize": None,  # long side in pixels for the method's input (errors stay in dataset pixels)
    "cache_bytes": 2 * 1024**3,  # LRU budget for descriptor images kept for later pairs
    "max_elements": 2**25,  # similarities alive at once in argmax_match
    "progress": True,  # rich progress bar over images and pairs
    "search": "coarse_to_fine",  # strided methods: coarse_to_fine | implicit | explicit (same matches)
}


@dataclass
class CoarseFeatures:
    """A strided method's descriptors: unit map ``(1, D, h, w)`` of stride ``stride`` standing for
    ``normalize(upsample(desc))`` at ``size`` ``(H, W)``; ``tables`` the search's per-image bounds
    (``cyclecorr.ops.coarse_to_fine.cell_bounds``, which hold ``inverse_norm (1, 1, H, W)``)."""

    desc: torch.Tensor
    stride: int
    size: tuple[int, int]
    tables: CellBounds

    @property
    def inverse_norm(self) -> torch.Tensor:
        return self.tables.inverse_norm

    def tensors(self) -> tuple[torch.Tensor, ...]:
        t = self.tables
        return (self.desc, t.inverse_norm, t.cell_inverse_norm, t.inv_max)


@dataclass
class EvalResult:
    """Everything one evaluation measured (``to_dict`` gives the JSON form).

    Attributes:
        method: the method's name.
        dataset: ``dataset.summary()``.
        metrics: ``cyclecorr.eval.metrics.summarize`` of all evaluated pairs.
        pairs: per evaluated pair: ``name``, ``source``, ``target``, ``object_id``, ``points``,
            ``mean_error`` (px), ``pck@k``, ``auc``, ``norm_error`` (means over its keypoints).
        skipped: the dataset's skipped items plus those skipped while evaluating.
        timing: seconds (``total``, ``describe``, ``load``, ``match``), ``describe_calls``,
            ``images``, ``fraction_outside_describe``.
        config: the evaluation options.
        errors: per evaluated pair, the ``(N,)`` pixel errors (not in ``to_dict``).
        predictions: per evaluated pair, the ``(N, 2)`` predicted ``(x, y)`` in target pixels (not
            in ``to_dict``); ``pairs[i]["pair_index"]`` is the pair's index in ``dataset.pairs``.
    """

    method: str
    dataset: dict
    metrics: dict
    pairs: list[dict]
    skipped: SkipLog
    timing: dict
    config: dict
    errors: list[np.ndarray] = field(default_factory=list, repr=False)
    predictions: list[np.ndarray] = field(default_factory=list, repr=False)

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "dataset": self.dataset,
            "metrics": self.metrics,
            "pairs": self.pairs,
            "skipped": self.skipped.to_dict(),
            "timing": self.timing,
            "config": self.config,
        }


def _nbytes(value: Any) -> int:
    """Bytes held by a cached descriptor image (``CoarseFeatures`` or tensors)."""
    tensors = value.tensors() if isinstance(value, CoarseFeatures) else value if isinstance(value, tuple) else (value,)
    return sum(t.numel() * t.element_size() for t in tensors)


def _scaled(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    """Pixel-centre coordinates under an image resize by ``scale = (sx, sy)``."""
    s = np.asarray(scale, dtype=np.float64)
    return (points + 0.5) * s - 0.5


def _unscaled(points: np.ndarray, scale: tuple[float, float]) -> np.ndarray:
    s = np.asarray(scale, dtype=np.float64)
    return (points + 0.5) / s - 0.5


class _Progress:
    """A rich progress bar over images and pairs (or nothing)."""

    def __init__(self, enabled: bool, label: str, images: int, pairs: int) -> None:
        self.bar = None
        if not enabled:
            return
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.bar = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), transient=True
        )
        self.bar.start()
        self.images = self.bar.add_task(f"{label}: images", total=images)
        self.pairs = self.bar.add_task(f"{label}: pairs", total=pairs)

    def advance(self, task: str, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.advance(getattr(self, task), n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


class _Run:
    """State of one evaluation (see the module docstring for the visiting order)."""

    def __init__(self, method, dataset: EvalDataset, conf: dict) -> None:
        self.method, self.dataset, self.conf = method, dataset, conf
        self.dense = is_dense(method)
        if conf["search"] not in SEARCHES:
            raise ValueError(f"search={conf['search']!r}: choose one of {SEARCHES}")
        self.coarse = self.dense and conf["search"] != "explicit" and hasattr(method, "describe_coarse")
        self.device = getattr(method, "device", torch.device("cpu"))
        self.cache = LRUCache(max_bytes=int(conf["cache_bytes"]), sizeof=_nbytes)
        self.skipped = SkipLog()
        self.bad: set[str] = set()
        self.scales: dict[str, tuple[float, float]] = {}
        self.timing = {"describe": 0.0, "load": 0.0, "normalize": 0.0, "match": 0.0, "describe_calls": 0}

    # -- images and descriptors ----------------------------------------------------------------
    def load(self, image_id: str) -> torch.Tensor | None:
        """``(1, 3, H', W')`` float input of the method, or ``None`` (recorded) for a bad file."""
        if image_id in self.bad:
            return None
        start = time.perf_counter()
        try:
            image = self.dataset.load_image(image_id)
        except image_read_errors() as err:
            self.bad.add(image_id)
            self.skipped.add("unreadable image file", image_id, str(err))
            return None
        finally:
            self.timing["load"] += time.perf_counter() - start
        h, w = image.shape[:2]
        if (h, w) != tuple(self.dataset.image(image_id).size):
            self.bad.add(image_id)
            self.skipped.add("image size mismatch", image_id, f"loaded {w}x{h}, dataset says {self.dataset.image(image_id).size}")
            return None
        if self.conf["resize"]:
            new_h, new_w = long_side_size((h, w), self.conf["resize"])
            image = resize_long_side(image, self.conf["resize"])
            self.scales[image_id] = (new_w / w, new_h / h)
        else:
            self.scales[image_id] = (1.0, 1.0)
        tensor = torch.from_numpy(np.array(image, dtype=np.uint8, order="C", copy=True)).permute(2, 0, 1)[None].float().div_(255.0)
        return tensor.to(self.device)

    def _timed(self, fn, *args):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        out = fn(*args)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.timing["describe"] += time.perf_counter() - start
        self.timing["describe_calls"] += 1
        return out

    def target_features(self, image_id: str, image: torch.Tensor | None = None):
        """Descriptor image ``(1, D, H', W')`` (dense) or grid ``(points, desc)`` (sparse)."""
        cached = self.cache.get(image_id)
        if cached is not None:
            return cached
        if image is None:
            image = self.load(image_id)
            if image is None:
                return None
        if self.coarse:
            desc, stride = self._timed(self.method.describe_coarse, image)
            size = tuple(image.shape[-2:])
            start = time.perf_counter()
            feats = CoarseFeatures(desc, stride, size, cell_bounds(desc, size, stride))
            self.timing["normalize"] += time.perf_counter() - start
        elif self.dense:
            feats = self._timed(self.method.describe, image)
            if feats.dim() != 4 or feats.shape[0] != 1 or tuple(feats.shape[-2:]) != tuple(image.shape[-2:]):
                raise ValueError(
                    f"method {self.method.name}: describe() must return (1, D, {image.shape[-2]}, {image.shape[-1]}), "
                    f"got {tuple(feats.shape)}"
                )
        else:
            points, desc = self._timed(self.method.describe_grid, image)
            feats = (points.float(), desc.float())
        return feats

    # -- the visit -----------------------------------------------------------------------------
    def run(self) -> list[np.ndarray | None]:
        pairs = self.dataset.pairs
        order = [r.id for r in self.dataset.images]
        position = {image_id: i for i, image_id in enumerate(order)}
        for p in pairs:
            for image_id in (p.source, p.target):
                if image_id not in position:
                    raise KeyError(f"{self.dataset.name}: pair {p.label} uses image {image_id!r} not in dataset.images")
        as_source, as_target = defaultdict(list), defaultdict(list)
        for index, p in enumerate(pairs):
            as_source[p.source].append(index)
            as_target[p.target].append(index)
        # an image is needed later (as a target of a pair whose source comes after it)
        self.pending = Counter(p.target for p in pairs if position[p.source] > position[p.target])
        needed_later = set(self.pending)
        self.queries: dict[int, torch.Tensor] = {}
        self.predictions: list[np.ndarray | None] = [None] * len(pairs)
        self.skipped_pairs: set[int] = set()
        self.progress = _Progress(self.conf["progress"], self.method.name, len(order), len(pairs))
        try:
            for image_id in order:
                self._visit(image_id, as_source[image_id], as_target[image_id], position, needed_later)
                self.progress.advance("images")
        finally:
            self.progress.close()
        missing = [pairs[i].label for i, p in enumerate(self.predictions) if p is None and i not in self.skipped_pairs]
        if missing:  # would be a bug in the visiting order, never silently dropped
            raise RuntimeError(f"pairs left unmatched: {missing[:5]}")
        return self.predictions

    def _visit(self, image_id, sources, targets, position, needed_later) -> None:
        pairs = self.dataset.pairs
        image = self.load(image_id)
        if image is None:
            for index in sources + targets:
                self._skip_pair(index, image_id)
            return
        feats = None
        if targets or (self.dense and sources):
            feats = self.target_features(image_id, image)
        if sources:
            scale = self.scales[image_id]
            points = [_scaled(pairs[i].points_source, scale) for i in sources]
            stacked = torch.from_numpy(np.concatenate(points)).float()
            if self.dense:  # one sampling call for all pairs of this source image
                start = time.perf_counter()
                if self.coarse:  # bilinear sampling of the coarse map = the full map's value there
                    desc = sample_descriptors(feats.desc, stacked.to(feats.desc.device)[None], stride=feats.stride)[0]
                else:
                    desc = sample_descriptors(feats, stacked.to(feats.device)[None], stride=1)[0]
                self.timing["match"] += time.perf_counter() - start
            else:
                desc = self._timed(self.method.describe_at, image, stacked).float()
            for index, chunk in zip(sources, torch.split(desc, [len(p) for p in points])):
                if index not in self.skipped_pairs:
                    self.queries[index] = chunk
        if feats is not None and image_id in needed_later:
            self.cache.put(image_id, feats)
        for index in targets:  # pairs whose source was visited before (or is this image)
            if index in self.queries and position[pairs[index].source] <= position[image_id]:
                self._match(index, feats)
        for index in sources:  # pairs whose target was visited before: descriptors from the cache
            target = pairs[index].target
            if index in self.queries and position[target] < position[image_id]:
                target_feats = self.target_features(target)
                if target_feats is None:
                    self._skip_pair(index, target)
                else:
                    self._match(index, target_feats)
                self.pending[target] -= 1
                if self.pending[target] <= 0:  # no later pair needs it: free the memory now
                    self.cache.discard(target)

    def _skip_pair(self, index: int, image_id: str) -> None:
        if index in self.skipped_pairs or self.predictions[index] is not None:
            return
        self.skipped_pairs.add(index)
        self.queries.pop(index, None)
        self.skipped.add("pair with a bad image", self.dataset.pairs[index].label, f"image {image_id} could not be used")
        self.progress.advance("pairs")

    def _match(self, index: int, feats) -> None:
        pair = self.dataset.pairs[index]
        queries = self.queries.pop(index)
        start = time.perf_counter()
        stats: dict = {}
        if self.coarse and self.conf["search"] == "coarse_to_fine":
            points, _ = argmax_match_coarse_to_fine(
                queries[None].to(feats.desc.dtype), feats.desc, feats.size, feats.stride, feats.tables,
                max_elements=self.conf["max_elements"], stats=stats,
            )
            for key, value in stats.items():
                self.timing[f"search_{key}"] = self.timing.get(f"search_{key}", 0) + value
            points = points[0]
        elif self.coarse:
            points, _ = argmax_match_upsampled(
                queries[None].to(feats.desc.dtype), feats.desc, feats.size, feats.stride, feats.inverse_norm,
                max_elements=self.conf["max_elements"],
            )
            points = points[0]
        elif self.dense:
            points, _ = argmax_match(queries[None].to(feats.dtype), feats, stride=1, max_elements=self.conf["max_elements"])
            points = points[0]
        else:
            grid, desc = feats
            # A 1 x M "map" of the grid descriptors: argmax_match's x coordinate is the grid index.
            flat = desc.t().reshape(1, desc.shape[1], 1, desc.shape[0])
            cells, _ = argmax_match(queries[None].to(flat.device), flat, stride=1, max_elements=self.conf["max_elements"])
            points = grid[cells[0, :, 0].round().long()]
        predicted = _unscaled(points.double().cpu().numpy(), self.scales[pair.target])
        self.timing["match"] += time.perf_counter() - start
        self.predictions[index] = predicted
        self.progress.advance("pairs")


def evaluate(method, dataset: EvalDataset, conf: dict | None = None, **kwargs: Any) -> EvalResult:
    """Evaluate a describer (see ``cyclecorr.eval.methods``) on a dataset.

    Args:
        method: a dense or sparse describer.
        dataset: an ``EvalDataset``.
        conf / kwargs: options of ``default_conf`` (``resize``, ``cache_bytes``, ``max_elements``,
            ``progress``, ``search``).

    Returns:
        An ``EvalResult``; pairs whose images could not be read are skipped and listed in its
        ``skipped`` log together with the dataset's own skipped items.
    """
    conf = merge_conf(default_conf, {**(conf or {}), **kwargs})
    start = time.perf_counter()
    runner = _Run(method, dataset, conf)
    predictions = runner.run()
    pair_rows, errors, diagonals, predicted_points = [], [], [], []
    for index, (pair, predicted) in enumerate(zip(dataset.pairs, predictions)):
        if predicted is None:
            continue
        err = pixel_errors(predicted, pair.points_target)
        h, w = dataset.image(pair.target).size
        diagonal = float(np.hypot(h, w))
        metrics = summarize([err], [diagonal])["keypoints"]
        pair_rows.append(
            {
                "name": pair.label,
                "pair_index": index,
                "source": pair.source,
                "target": pair.target,
                "object_id": pair.object_id,
                "points": int(len(err)),
                "mean_error": float(err.mean()),
                **{column: values["mean"] for column, values in metrics.items()},
            }
        )
        errors.append(err)
        predicted_points.append(predicted)
        diagonals.append(diagonal)
    total = time.perf_counter() - start
    timing = dict(runner.timing)
    timing.update(
        total=total,
        images=len(dataset.images),
        fraction_outside_describe=(1.0 - timing["describe"] / total) if total > 0 else float("nan"),
    )
    skipped = SkipLog()
    skipped.merge(dataset.skipped)
    skipped.merge(runner.skipped)
    return EvalResult(
        method=method.name,
        dataset=dataset.summary(),
        metrics=summarize(errors, diagonals),
        pairs=pair_rows,
        skipped=skipped,
        timing=timing,
        config={**conf, "dataset": dict(getattr(dataset, "conf", {}) or {})},
        errors=errors,
        predictions=predicted_points,
    )
