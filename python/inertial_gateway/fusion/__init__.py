"""GTSAM fusion of wheel odometry, GPS and compass heading (paper section IV; design and measurements in
docs/fusion.md).

Layers, imports one way: `factors` (factor errors, factor constructors, noise models) <- `track` (the odometry
track, pre-integration, alignment) <- `online` (`OnlineFusion`, the daemon's fixed-lag smoother at GPS rate, and
the replay of a drive through it) <- `batch` (the paper's batch graph and the batch building blocks) <-
`calibration` (radius scales and track width from GPS) <- `offline` (whole drives: `fuse`, `fuse_online`,
`fuse_batch`). Positions are UTM metres (easting, northing), yaw ENU radians; every setting is a
`config.FusionConfig` field.
"""

from .calibration import calibrate, reintegrate
from .offline import fuse, fuse_batch, fuse_online
from .online import FusedPose, OnlineFusion

__all__ = ["FusedPose", "OnlineFusion", "calibrate", "fuse", "fuse_batch", "fuse_online", "reintegrate"]
