"""Validation during training: held-out images, label-free scores, labelled PCK, the best model.

Unordered training has no labels, and its loss keeps falling while cross-scene matching can get
worse than the untrained start (docs/validation.md). Every run therefore holds out a share of its
images (never trained on) and scores the network on them at step 0 and at every checkpoint.

Label-free scores (higher is better, all in [0, 1]), on fixed held-out triplets ``(A, A^, B)``:
``A`` a held-out image, ``A^`` a fixed augmented copy of it (known map), ``B`` another held-out
image. Matching is hard (argmax over the stride-8 cells), not the training's soft expectation:

* ``cycle``: A's point -> its nearest cell in B -> that cell's nearest cell in A^ lands within
  ``radius`` pixels of the point's true place in A^ (the training cycle, made discrete).
* ``mutual``: the same cycle back into A itself (no augmentation): nearest neighbours that are mutual
  within ``radius``.
* ``identical``: A's point -> its nearest cell in A^ within ``radius`` (augmentation invariance).
* ``fg_to_fg`` (with masks only): the share of A's foreground points whose nearest cell in B is on
  B's foreground: a static-scene shortcut sends them to the background where the object stood.
* ``*_fg``: ``cycle``, ``mutual``, ``identical`` over A's foreground points only (with masks).

Labelled validation (``validation.keypoints``, COCO keypoints as ``cyclecorr evaluate`` reads them):
PCK@10 and AUC of :func:`cyclecorr.eval.evaluate` with the network being trained. The labelled
images are taken out of the training images first (:func:`annotated_images`: by resolved path, and
by file name for entries that hold only a name) and named in ``split.json`` (``annotated``).

One module per job: ``split`` (the hold-out split, ``split.json``), ``label_free`` and ``labelled``
(the scores), ``figure`` (the heatmap), ``summary`` (the sentence and ``summary.json``), ``callback``
(:class:`Validation`), ``build`` (:func:`build_validation` from a training config). Their names, and
the score names of :mod:`cyclecorr.train.selection`, are importable from here.
"""

from cyclecorr.train.selection import (
    LABEL_FREE_SCORES,
    LABELLED_SCORES,
    SCORE_CHOICES,
    SELECTION_RULES,
    PointScores,
    decide,
)
from cyclecorr.train.validation.build import build_validation, choose_score, load_held_out
from cyclecorr.train.validation.callback import Validation
from cyclecorr.train.validation.figure import heatmap_figure
from cyclecorr.train.validation.label_free import (
    Triplets,
    build_triplets,
    describe_batches,
    label_free_points,
    label_free_scores,
)
from cyclecorr.train.validation.labelled import LiveDescriber, labelled_points, labelled_scores
from cyclecorr.train.validation.split import annotated_images, split_holdout, write_split
from cyclecorr.train.validation.summary import summary_sentence, unvalidated_summary, write_summary

__all__ = [
    "LABEL_FREE_SCORES",
    "LABELLED_SCORES",
    "SCORE_CHOICES",
    "SELECTION_RULES",
    "PointScores",
    "decide",
    "split_holdout",
    "write_split",
    "annotated_images",
    "Triplets",
    "build_triplets",
    "describe_batches",
    "label_free_points",
    "label_free_scores",
    "LiveDescriber",
    "labelled_points",
    "labelled_scores",
    "heatmap_figure",
    "summary_sentence",
    "write_summary",
    "unvalidated_summary",
    "Validation",
    "load_held_out",
    "choose_score",
    "build_validation",
]
