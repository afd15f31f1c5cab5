"""Retrieval pairing (``pairing.mode: retrieval``): B drawn among the images most similar to A.

Random pairing (the paper's) makes B any other image of the set, so in a varied collection the
cycle A -> B -> A^ often has no true correspondence in B at all. Retrieval pairing describes every
training image once, before the first step, with the start network (after the PCA head or the
--init weights): its global descriptor is the mean of the unit descriptors of the stride-8 map of
the image's centre crop at the training size, L2-normalised. Each image's candidates are the
``pairing.k`` other training images of highest cosine similarity (ties: the lower index), and
the dataset draws B uniformly among them (:meth:`UnorderedImageDataset.set_candidates`).

Only training images take part (the validation split is held out before). The lists are written
to ``OUT/neighbours.json`` and a resumed run reads them back instead of describing anew, so it
draws the same pairs as an uninterrupted one.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from cyclecorr.files import atomic_write_text
from cyclecorr.models.modes import eval_mode

log = logging.getLogger("cyclecorr.train")

NEIGHBOURS_FILE = "neighbours.json"


@torch.no_grad()
def global_descriptors(model: torch.nn.Module, paths: Sequence[str | os.PathLike], size: tuple[int, int],
                       batch: int = 8) -> torch.Tensor:
    """``(V, D)`` float32 unit global descriptors of the images at ``paths`` (CPU).

    Each image is resized to cover ``size`` ``(H, W)`` and centre-cropped (the same every time),
    described by ``model`` in eval mode (each layer's mode restored), its ``(D, h, w)`` unit map
    averaged over the cells and normalised. An unreadable image gets a row of NaN."""
    from cyclecorr.data.images import ImageReadError, apply_resize, load_image, plan_resize, to_tensor

    device = next(model.parameters()).device
    rows: list[torch.Tensor | None] = []
    pending: list[tuple[int, torch.Tensor]] = []

    def flush() -> None:
        if not pending:
            return
        images = torch.stack([image for _, image in pending]).to(device)
        pooled = model(images).float().mean(dim=(2, 3))
        pooled = torch.nn.functional.normalize(pooled, dim=1).cpu()
        for (index, _), row in zip(pending, pooled):
            rows[index] = row
        pending.clear()

    with eval_mode(model):  # each layer's mode restored (frozen BatchNorm stays frozen)
        for index, path in enumerate(paths):
            rows.append(None)
            try:
                image = load_image(path)
            except ImageReadError as err:
                log.warning("retrieval pairing: skipping unreadable image: %s", err)
                continue
            plan = plan_resize(image.shape[:2], tuple(size), "crop")
            pending.append((index, to_tensor(apply_resize(image, plan))))
            if len(pending) == batch:
                flush()
        flush()
    dim = next((r.shape[0] for r in rows if r is not None), 1)
    return torch.stack([r if r is not None else torch.full((dim,), math.nan) for r in rows])


def nearest_neighbours(desc: torch.Tensor, k: int, chunk: int = 256) -> list[list[int]]:
    """For each row of ``desc`` ``(V, D)`` (unit rows; NaN rows: unreadable images), the indices of
    the ``k`` other rows of highest cosine similarity, most similar first, ties broken by the lower
    index. A row never lists itself nor a NaN row; a NaN row lists nothing. Similarities are
    computed ``chunk`` rows at a time (memory ``chunk x V``, not ``V x V``)."""
    if k < 1:
        raise ValueError(f"pairing.k must be >= 1, got {k}")
    v = desc.shape[0]
    bad = torch.isnan(desc).any(dim=1)
    clean = torch.where(bad[:, None], torch.zeros_like(desc), desc).double()
    keep = min(k, v)
    out: list[list[int]] = []
    for start in range(0, v, chunk):
        rows = torch.arange(start, min(start + chunk, v))
        sim = clean[rows] @ clean.T  # (chunk, V)
        sim[:, bad] = -math.inf
        sim[torch.arange(len(rows)), rows] = -math.inf  # never the image itself
        # stable: equal similarities keep the index order, so the lists do not depend on the sort's internals
        order = torch.sort(-sim, dim=1, stable=True).indices[:, :keep]
        finite = torch.isfinite(sim.gather(1, order))
        for r, i in enumerate(rows.tolist()):
            out.append([] if bad[i] else order[r][finite[r]].tolist())
    return out


def write_neighbours(path: Path, paths: Sequence[str | os.PathLike], neighbours: Sequence[Sequence[int]], k: int,
                     size: tuple[int, int]) -> None:
    """``path`` as JSON: ``k``, ``size``, the image ``paths`` and per image its ``neighbours``
    (indices into ``paths``), written atomically."""
    record = {
        "k": int(k),
        "size": [int(size[0]), int(size[1])],
        "descriptor": "mean of the start network's unit stride-8 descriptors of the centre crop, L2-normalised",
        "paths": [str(p) for p in paths],
        "neighbours": [[int(j) for j in row] for row in neighbours],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(record))


def read_neighbours(path: Path, paths: Sequence[str | os.PathLike]) -> tuple[list[list[int]], dict[str, Any]]:
    """The candidate lists of ``path`` mapped onto ``paths`` (the dataset's images now), and the
    file's record. Matched by image path: an image the file does not name gets no candidates (B
    then drawn uniformly), a listed neighbour no longer among ``paths`` is dropped."""
    try:
        record = json.loads(Path(path).read_text())
        names, lists = record["paths"], record["neighbours"]
        if len(names) != len(lists):
            raise ValueError(f"{len(names)} paths but {len(lists)} neighbour lists")
        if any(not isinstance(j, int) or not 0 <= j < len(names) for row in lists for j in row):
            raise ValueError("a neighbour index out of range")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a readable neighbour file ({err}); start anew (--resume none) to "
                         "write it again") from None
    index = {str(p): i for i, p in enumerate(paths)}
    by_name = {str(name): row for name, row in zip(names, lists)}
    out, unknown = [], 0
    for i, p in enumerate(paths):
        row = by_name.get(str(p))
        if row is None:
            unknown += 1
            out.append([])
            continue
        out.append([index[str(names[j])] for j in row if str(names[j]) in index and index[str(names[j])] != i])
    if unknown:
        log.warning("%s does not list %d of the %d training images (the folder changed since the run began): "
                    "their B is drawn uniformly", path, unknown, len(paths))
    return out, record


def retrieval_candidates(model: torch.nn.Module, paths: Sequence[str | os.PathLike], k: int, size: tuple[int, int],
                         out: Path, resuming: bool) -> list[list[int]]:
    """The candidate lists of retrieval pairing for the training images ``paths``.

    A fresh run describes the images with ``model`` (the start network), writes
    ``out/neighbours.json`` and returns the lists; a resumed run reads that file (never describes
    anew: the network has trained since) and fails without it."""
    file = Path(out) / NEIGHBOURS_FILE
    if resuming:
        if not file.is_file():
            raise ValueError(
                f"pairing.mode is retrieval but {file} is missing: the run began with random pairing (or the "
                "file was deleted), and its start network is gone; resume with pairing.mode=random, or start "
                "anew (--resume none)"
            )
        lists, record = read_neighbours(file, paths)
        if int(record.get("k", k)) != int(k):
            log.warning("pairing.k is %d but %s was written with k %d: the file's lists are used", k, file,
                        record.get("k"))
        log.info("retrieval pairing: candidate lists read from %s", file)
        return lists
    if k >= len(paths) - 1:
        log.warning("pairing.k %d >= the %d other training images: every image is a candidate (random pairing)",
                    k, len(paths) - 1)
    started = time.perf_counter()
    lists = nearest_neighbours(global_descriptors(model, paths, size), k)
    write_neighbours(file, paths, lists, k, size)
    log.info("retrieval pairing: the %d nearest of %d training images by the start network, in %.1f s (%s)",
             min(k, len(paths) - 1), len(paths), time.perf_counter() - started, file)
    return lists
