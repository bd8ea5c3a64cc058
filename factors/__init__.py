"""factors: everything GTSAM.

Pose, IMU, odometry and altitude factors and the iSAM2 / batch / fixed-lag
back ends. This package imports numpy and gtsam only.
"""

from __future__ import annotations

import logging

logging.getLogger(__name__).addHandler(logging.NullHandler())
