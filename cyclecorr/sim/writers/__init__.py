"""The simulator outputs, one module each: unordered RGB (``unordered``), multi-view RGB-D
(``multiview``), the keypoint benchmark (``benchmark``) and the paper's regime (``paper``), on the
shared files and contact sheets of ``output``.

Every generator takes a ``seed``; scene ``s`` draws from ``numpy.random.default_rng([seed, s, ...])``
so the same seed gives byte-identical files, and scene ``s`` does not depend on how many scenes
were asked for. Folder layouts are described in ``docs/sim.md``; the names of their files are those of
``cyclecorr.data.sim_layout``, where the readers of these folders find them too.
"""

from cyclecorr.sim.writers.benchmark import (
    BENCHMARK_CONF,
    CORNER_SHIFT,
    KeypointBank,
    annotate_view,
    generate_benchmark,
    to_corner_origin,
)
from cyclecorr.sim.writers.multiview import MULTIVIEW_CONF, generate_multiview, orbit_cameras
from cyclecorr.sim.writers.output import contact_sheet
from cyclecorr.sim.writers.paper import (
    PAPER_BOX,
    PAPER_HEIGHT,
    PAPER_NUM_OBJECTS,
    PAPER_TEST_CONF,
    PAPER_TRAIN_CONF,
    PAPER_VAL,
    PAPER_VAL_STREAM,
    FrameGeometry,
    generate_paper,
    object_correspondences,
    paper_assets,
    write_paper_pairs,
    write_paper_val,
)
from cyclecorr.sim.writers.unordered import (
    SMALL_OBJECTS_CONF,
    TOP_DOWN_CONF,
    TOP_DOWN_HEIGHT,
    UNORDERED_CONF,
    generate_unordered,
    unordered_frames,
)

__all__ = [
    "BENCHMARK_CONF", "CORNER_SHIFT", "KeypointBank", "annotate_view", "generate_benchmark", "to_corner_origin",
    "MULTIVIEW_CONF", "generate_multiview", "orbit_cameras",
    "contact_sheet",
    "PAPER_BOX", "PAPER_HEIGHT", "PAPER_NUM_OBJECTS", "PAPER_TEST_CONF", "PAPER_TRAIN_CONF", "PAPER_VAL",
    "PAPER_VAL_STREAM", "FrameGeometry", "generate_paper", "object_correspondences", "paper_assets",
    "write_paper_pairs", "write_paper_val",
    "SMALL_OBJECTS_CONF", "TOP_DOWN_CONF", "TOP_DOWN_HEIGHT", "UNORDERED_CONF", "generate_unordered",
    "unordered_frames",
]
