"""The heatmap figure of labelled validation (logged to TensorBoard)."""

from __future__ import annotations

import numpy as np
import torch

from cyclecorr.models.modes import eval_mode
from cyclecorr.ops.correspondence import sample_descriptors


def heatmap_figure(model: torch.nn.Module, dataset, resize: int | None):
    """A matplotlib figure of one query of the first pair: source point, similarity over the target,
    the true and the predicted location (logged to TensorBoard with labelled validation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch.nn.functional as F

    from cyclecorr.data.images import resize_long_side, to_tensor

    pair = dataset.pairs[0]
    src, tgt = dataset.load_image(pair.source), dataset.load_image(pair.target)
    # as evaluate(resize=...) sees the images; pixel centres scale about the corner
    src_r, tgt_r = resize_long_side(src, resize), resize_long_side(tgt, resize)
    scale, tscale = src_r.shape[1] / src.shape[1], tgt_r.shape[1] / tgt.shape[1]
    src, tgt = src_r, tgt_r
    point = (torch.as_tensor(pair.points_source[:1], dtype=torch.float32) + 0.5) * scale - 0.5
    truth = (np.asarray(pair.points_target[0]) + 0.5) * tscale - 0.5
    with eval_mode(model):  # frozen BatchNorm stays frozen after it
        with torch.no_grad():
            desc_s = model.describe(to_tensor(src)[None], upsample=True)
            desc_t = model.describe(to_tensor(tgt)[None], upsample=True)
    q = sample_descriptors(desc_s, point[None])[0, 0]
    heat = torch.einsum("d,dhw->hw", q, F.normalize(desc_t[0], dim=0)).numpy()
    pred = np.unravel_index(np.argmax(heat), heat.shape)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    axes[0].imshow(src)
    axes[0].plot(point[0, 0], point[0, 1], "c+", markersize=12, mew=2)
    axes[0].set_title("query")
    axes[1].imshow(tgt)
    axes[1].imshow(heat, cmap="jet", alpha=0.5, vmin=-1, vmax=1)
    axes[1].plot(truth[0], truth[1], "g+", markersize=12, mew=2, label="true")
    axes[1].plot(pred[1], pred[0], "rx", markersize=10, mew=2, label="best match")
    axes[1].legend(loc="lower right", fontsize=7)
    axes[1].set_title("cosine similarity")
    for ax in axes:
        ax.axis("off")
    fig.tight_layout()
    return fig
