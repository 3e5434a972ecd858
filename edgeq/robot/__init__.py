"""``edgeq.robot``: a real robot's sensors and middleware around :class:`edgeq.Runtime`.

Sources and sinks, above ``edgeq/runtime/`` (the runtime imports nothing of this package):

- ``messages.py``: ROS message <-> numpy, written once for every source and sink here:
  ``sensor_msgs/Image`` (colour and depth, REP 117), ``CompressedImage``, ``CameraInfo``,
  ``geometry_msgs/TransformStamped`` (REP 103), and the fields of the messages edgeq publishes;
- ``tf.py``: camera frame -> base frame over ``/tf_static`` and ``/tf``; ``poses.py``: VPG's
  ``camera_pose.txt`` / ``camera_depth_scale.txt``;
- ``pairing.py``: colour and depth paired by stamp within a slop (``ApproximateTimeSynchronizer``);
- ``bag.py``: ROS 1 ``.bag``, ROS 2 ``.db3`` and ``.mcap`` read with ``rosbags``; ``replay.py``:
  their camera frames through :class:`edgeq.ClosedLoop` (every frame, or at the recorded rate);
- ``record.py``: what the loop saw and decided, as an MCAP recording Foxglove opens, or as a
  ROS bag beside the input;
- ``ros1.py``: a ROS 1 node (``rospy``); ``realsense.py``: an Intel RealSense (``pyrealsense2``).

The libraries each part needs are optional (``pip install 'edgeq[ros]'``) and imported when the
part is used (:func:`require`). Torch-free, Python 3.8 compatible.
"""

from __future__ import annotations

import importlib
from typing import Any

from ..errors import MissingDependency

#: the extra that installs rosbags, mcap and pyrealsense2
EXTRA = "ros"


def require(module: str, purpose: str) -> Any:
    """``import module``, or a one-line :class:`MissingDependency` naming ``pip install 'edgeq[ros]'``.

    A library that is installed but cannot load (pyrealsense2 without the system's libusb) says why.
    """
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and module.split(".")[0] == e.name.split(".")[0]:
            raise MissingDependency(module.split(".")[0], EXTRA, purpose) from None
        raise MissingDependency(f"{module} (missing {e.name})", EXTRA, purpose) from None
    except ImportError as e:
        from ..errors import EdgeqError, first_line

        raise EdgeqError(
            f"{module} is installed but cannot load ({first_line(e)}); needed for {purpose}"
        ) from None
