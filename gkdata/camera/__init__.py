"""The camera: intrinsics, distortion, extrinsics (numpy + OpenCV + PyYAML; never torch).

Frames are those of ``../shared/CONVENTIONS.md``, "3-D grasp poses" (the OpenCV / ROS optical
frame: x right, y down, z forward, metres; ``T_base_camera`` maps camera-frame points to the robot
base frame).

Modules:

* :mod:`gkdata.camera.model`: :class:`~gkdata.camera.model.Camera` (deproject, project,
  undistort with OpenCV) and :func:`~gkdata.camera.model.check_transform`;
* :mod:`gkdata.camera.files`: reading a ROS ``camera_info`` YAML, a ``{fx, fy, cx, cy[, dist]}``
  JSON / YAML, and an extrinsics file, with errors naming file, field and value;
* :mod:`gkdata.camera.depth`: depth files -> float32 metres (integers are millimetres, floats
  metres, unless a scale says otherwise; an implausible range refused);
* :mod:`gkdata.camera.rotation`: rotation matrices <-> quaternions ``(x, y, z, w)``.
"""

from gkdata.camera.depth import DepthFileError, DepthImage, DepthScaleError, read_depth
from gkdata.camera.files import CameraFileError, camera_from_dict, read_camera, read_extrinsics
from gkdata.camera.model import Camera, check_transform
from gkdata.camera.rotation import matrix_to_quaternion, quaternion_to_matrix

__all__ = [
    "Camera",
    "CameraFileError",
    "DepthFileError",
    "DepthImage",
    "DepthScaleError",
    "read_depth",
    "camera_from_dict",
    "read_camera",
    "read_extrinsics",
    "check_transform",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
]
