"""Retrieval pairing (pairing.mode: retrieval): neighbour lists by the start network's global
descriptor, the dataset's draw among them, the file a resumed run reads back."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from cyclecorr.data.folder import UnorderedImageDataset
from cyclecorr.models import create_model
from cyclecorr.train.pairing import global_descriptors, nearest_neighbours, read_neighbours, write_neighbours


@pytest.fixture(scope="module")
def two_groups(tmp_path_factory) -> Path:
    """Eight textures, even numbers red-ish, odd ones blue-ish: each its own noise of the same two
    scales, so colour is the one thing a group shares."""
    out = tmp_path_factory.mktemp("two_groups")
    rng = np.random.default_rng(0)
    for k in range(8):
        coarse = np.kron(rng.random((12, 16, 1)), np.ones((8, 8, 1)))
        noise = 0.5 * coarse + 0.5 * rng.random((96, 128, 1))
        tint = np.array([0.9, 0.2, 0.1]) if k % 2 == 0 else np.array([0.1, 0.3, 0.9])
        image = (noise * tint).clip(0, 1)
        Image.fromarray((255 * image).astype(np.uint8)).save(out / f"texture{k}.png")
    return out


def test_retrieval_neighbours_come_from_the_same_group(two_groups):
    paths = sorted(two_groups.glob("*.png"))
    torch.manual_seed(0)
    model = create_model("efficientnet_lite0", dim=64, pretrained=True)
    desc = global_descriptors(model, paths, (64, 80))
    assert desc.shape == (8, 64) and torch.allclose(desc.norm(dim=1), torch.ones(8))
    assert model.training  # the mode is restored
    for i, row in enumerate(nearest_neighbours(desc, 3)):
        group = int(paths[i].stem[-1]) % 2
        assert len(row) == 3 and i not in row
        assert all(int(paths[j].stem[-1]) % 2 == group for j in row), (i, row)


def test_nearest_neighbours_order_ties_and_unreadable_rows():
    desc = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [float("nan"), 0.0]])
    lists = nearest_neighbours(desc, 2, chunk=2)
    assert lists[0] == [1, 3] and lists[1] == [0, 3] and lists[3] == [0, 1]  # ties: the lower index first
    assert lists[2] == [0, 1] and lists[4] == []  # never itself, never the unreadable image
    assert nearest_neighbours(desc, 10)[2] == [0, 1, 3]


def test_the_dataset_draws_b_only_among_the_candidates(two_groups, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(two_groups, data)
    dataset = UnorderedImageDataset(data, size=(32, 40), length=40)
    candidates = [[(i + 2) % 8, (i + 4) % 8] for i in range(8)]
    dataset.set_candidates(candidates)
    (data / dataset.paths[4].name).write_bytes(b"not an image")  # a candidate that turns out unreadable
    seen = set()
    for epoch in range(3):
        dataset.set_epoch(epoch)
        for item in range(len(dataset)):
            out = dataset[item]
            if out["index_a"] == 4:
                continue
            a, b = out["index_a"], out["index_b"]
            assert b != a and b in candidates[a] and b != 4, (a, b)
            seen.add((a, b))
    assert str(dataset.paths[4]) in dataset.skipped
    assert len(seen) > 8  # both candidates of most images were drawn
    with pytest.raises(ValueError, match="image itself"):
        dataset.set_candidates([[i] for i in range(8)])
    with pytest.raises(ValueError, match="out of range"):
        dataset.set_candidates([[8]] * 8)
    dataset.keep_images([0, 2, 4, 6])  # a split: candidates follow the kept images
    assert dataset.candidates == [[1, 2], [2, 3], [3, 0], [0, 1]]


def test_neighbour_files_are_read_back_by_path(tmp_path):
    paths = [f"/x/{n}.png" for n in "abcd"]
    write_neighbours(tmp_path / "n.json", paths, [[1, 2], [0], [3, 0], [2]], 2, (64, 80))
    lists, record = read_neighbours(tmp_path / "n.json", ["/x/d.png", "/x/a.png", "/x/c.png", "/x/e.png"])
    assert record["k"] == 2 and record["size"] == [64, 80]
    # d -> c; a -> (b gone), c; c -> d, a; e is new: no candidates (B uniform)
    assert lists == [[2], [2], [0, 1], []]
