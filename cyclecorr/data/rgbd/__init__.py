"""RGB-D frame folders (7-Scenes layout) and ground-truth correspondences by depth reprojection.

One folder holds consecutive frames of one camera::

    camera-intrinsics.txt        3 x 3 K (fx, 0, cx / 0, fy, cy / 0, 0, 1), whitespace separated
    frame-000000.color.jpg       colour image (.jpg or .png)
    frame-000000.depth.png       16-bit depth, millimetres by default (0 and 65535: no measurement)
    frame-000000.pose.txt        4 x 4 camera-to-world pose, metres
    ...

``RGBDFolder`` indexes and reads such a folder (checking every file), ``pair_correspondences``
turns one frame pair into point correspondences with ``cyclecorr.geometry.reproject`` (occlusion
test against the target depth, optional photometric test) and ``RGBDCorrespondenceDataset`` serves
random frame pairs at a training size for supervised training. The evaluation loader
``cyclecorr.eval.datasets.rgbd.RGBDPairs`` uses the same code. See ``docs/rgbd.md``.

The depth map is assumed to be registered to the colour image (same pixel grid), as the usual
7-Scenes tools do; on 7-Scenes it is not exactly, which costs a few pixels (``docs/rgbd.md``).

One module per job: ``folder`` (reading, checking and writing frame folders), ``correspondences``
(reprojection of a frame pair), ``dataset`` (the training dataset); their names are all importable
from here.
"""

from cyclecorr.data.rgbd.correspondences import pair_correspondences, photometric_error, scale_points
from cyclecorr.data.rgbd.dataset import RGBDCorrespondenceDataset
from cyclecorr.data.rgbd.folder import RGBDFolder, RGBDFrame, RGBDFrameError, parse_frames, write_rgbd_frame

__all__ = [
    "RGBDFrameError",
    "RGBDFrame",
    "RGBDFolder",
    "parse_frames",
    "write_rgbd_frame",
    "pair_correspondences",
    "photometric_error",
    "scale_points",
    "RGBDCorrespondenceDataset",
]
