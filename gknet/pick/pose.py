"""Pixel grasps -> metric 6-DoF grasp poses (numpy + OpenCV; no torch).

Frames exactly as ``../shared/CONVENTIONS.md``, "3-D grasp poses":

* camera frame: the OpenCV / ROS optical frame (x right, y down, z forward), metres; a pixel
  ``(u, v)`` at depth ``z`` deprojects to ``((u - cx) z / fx, (v - cy) z / fy, z)`` after
  undistortion (:class:`gkdata.camera.Camera`);
* gripper frame: origin at the grasp point (between the fingertips); ``z`` the approach (from the
  gripper into the scene); ``x`` the closing axis, from the left-middle keypoint ``lm = c - w/2 u``
  towards the right-middle ``rm = c + w/2 u`` (``u = (cos theta, sin theta)``), lifted to 3-D and
  made orthogonal to ``z``; ``y = z x x``. ``rotation`` maps gripper-frame vectors to the camera
  (or base) frame, its columns are x, y, z; ``quaternion`` is the same rotation ``(x, y, z, w)``;
* base frame: ``T_base_camera @ [p, 1]`` (extrinsics), the rotation ``R_base_camera @ R``.

How :func:`grasp_poses` gets each pose, for a grasp ``(cx, cy, w, h, theta)`` in the depth image's
pixels:

1. approach axis ``a``: ``camera``: the optical axis ``(0, 0, 1)``; ``table``: the support plane's
   normal pointing away from the camera (into the table), the plane fitted by
   :func:`gknet.pick.support.fit_support_plane` (on the undistorted depth when the camera has
   distortion; or a plane / table depth the caller already has, see :func:`support_normal`);
2. the region between the fingers (the grasp's own ``w x h`` rectangle) is sampled on a grid;
   its valid depths are deprojected to 3-D points;
3. **depth rule: the top surface between the fingers.** The points nearest the gripper along
   ``a`` (within ``top_band`` metres of the 5th percentile) are the top surface; a plane is
   fitted to them (least squares, refitted once without the points more than 2 mm off it).
   ``depth_offset`` metres along ``a`` are added to the grasp point (positive = deeper, e.g. to
   close the fingers below an object's top edge). Where no plane can be fitted (fewer than
   3 top points, or all on a line) the top surface is taken as level at the top points' median
   depth;
4. ``lm`` and ``rm`` (and the jaw's ends ``c -+ h/2 v``) are deprojected onto the same surface.
   The grasp point (the pose's position) is the midpoint of the two fingertip points, moved by
   ``depth_offset``; it projects onto the pixel centre ``(cx, cy)`` up to perspective (the mean
   of two projections is not the projection of the mean: a fraction of a pixel for a tilted top).
   The closing axis ``x`` is ``rm - lm`` with its component along ``a`` removed; the opening
   ``opening_m`` is the length of that projected vector (the distance the fingers travel while
   approaching along ``a``); ``jaw_m`` likewise from the jaw's ends.

A flat top is recovered exactly (tests/test_pose.py renders boxes on a tilted table, with and
without lens distortion: position, opening and closing axis to within a fraction of a millimetre
/ degree); a curved top is approximated by the plane of its highest part.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from gkdata.camera import Camera, CameraFileError, check_transform, matrix_to_quaternion
from gkdata.geometry import as_grasps
from gknet.pick.scoring import depth_at_points, rect_grid_points
from gknet.pick.support import SupportPlane, fit_support_plane, support_depth_at

__all__ = [
    "APPROACHES",
    "POSE_REASONS",
    "GraspPoses",
    "PoseSetup",
    "grasp_poses",
    "project_poses",
    "read_pose_setup",
    "support_normal",
]

#: approach modes of :func:`grasp_poses`
APPROACHES = ("camera", "table")
#: why a grasp has no pose
POSE_REASONS = ("not_finite", "outside_image", "no_depth_between_fingers")


@dataclass(frozen=True)
class GraspPoses:
    """Poses of ``N`` grasps (input order). ``position`` ``(N, 3)`` metres, ``rotation`` ``(N, 3, 3)``
    (columns: closing x, y, approach z), ``quaternion`` ``(N, 4)`` ``(x, y, z, w)``, ``opening_m``,
    ``jaw_m`` ``(N,)`` metres, all NaN where ``valid`` is False; ``reason`` ``""`` or one of
    :data:`POSE_REASONS`; ``frame`` ``"camera"`` or ``"base"``; ``approach`` the mode."""

    position: np.ndarray
    rotation: np.ndarray
    quaternion: np.ndarray
    opening_m: np.ndarray
    jaw_m: np.ndarray
    valid: np.ndarray
    reason: tuple[str, ...]
    frame: str
    approach: str

    def __len__(self) -> int:
        return len(self.valid)

    def in_base(self, extrinsics: npt.ArrayLike) -> GraspPoses:
        """These camera-frame poses in the robot base frame (``T_base_camera`` 4x4)."""
        if self.frame != "camera":
            raise ValueError("in_base: the poses are not in the camera frame")
        t = check_transform(extrinsics)
        rot = t[:3, :3] @ self.rotation
        quat = np.full_like(self.quaternion, np.nan)
        if self.valid.any():
            quat[self.valid] = matrix_to_quaternion(rot[self.valid])
        return replace(
            self, position=self.position @ t[:3, :3].T + t[:3, 3], rotation=rot, quaternion=quat, frame="base"
        )

    def as_dict(self, i: int) -> dict[str, Any] | None:
        """Pose ``i`` as the pick / prediction JSON writes it, or None when it has none."""
        if not self.valid[i]:
            return None
        return {
            "frame": self.frame,
            "position": [float(v) for v in self.position[i]],
            "rotation": [[float(v) for v in row] for row in self.rotation[i]],
            "quaternion": [float(v) for v in self.quaternion[i]],
            "opening_m": float(self.opening_m[i]),
            "jaw_m": float(self.jaw_m[i]),
        }


@dataclass(frozen=True)
class PoseSetup:
    """What turns pixel grasps into poses: the camera, ``T_base_camera`` (or None), the approach
    mode and the depth offset (metres along the approach), as :func:`grasp_poses` takes them."""

    camera: Camera
    extrinsics: np.ndarray | None = None
    approach: str = "camera"
    depth_offset: float = 0.0
    camera_path: str | None = None
    extrinsics_path: str | None = None

    def check_image(self, shape: tuple[int, int], what: str) -> None:
        """Refuse (ValueError naming both) a depth image whose size is not the camera's; for a
        camera file without a size, check the intrinsics over this image instead
        (:meth:`gkdata.camera.Camera.check_over_image`: principal point, distortion round trip;
        CameraFileError, a usage error as the file's other checks)."""
        cam = self.camera
        if cam.width is None or cam.height is None:
            try:
                cam.check_over_image(int(shape[1]), int(shape[0]))
            except ValueError as exc:
                raise CameraFileError(f"{exc} ({what} is {shape[1]}x{shape[0]})") from None
        elif (cam.width, cam.height) != (shape[1], shape[0]):
            raise ValueError(
                f"{what} is {shape[1]}x{shape[0]}, the camera {self.camera_path or cam.source} is {cam.width}x{cam.height}"
            )

    def as_dict(self) -> dict[str, Any]:
        """JSON-able, for the pick / prediction documents."""
        return {
            "camera": {**self.camera.as_dict(), "source": self.camera_path or self.camera.source},
            "extrinsics": self.extrinsics_path,
            "approach": self.approach,
            "depth_offset": float(self.depth_offset),
        }

    def poses(
        self, grasps: npt.ArrayLike, depth: npt.ArrayLike, support: Any = None
    ) -> tuple[GraspPoses, GraspPoses]:
        """:func:`grasp_poses` with this setup (``support`` as there): ``(camera-frame poses, the
        poses to report)``, the second in the base frame when the setup has extrinsics."""
        cam = grasp_poses(
            grasps,
            depth,
            self.camera,
            approach=self.approach,
            support=support,
            depth_offset=self.depth_offset,
        )
        return cam, cam if self.extrinsics is None else cam.in_base(self.extrinsics)


def read_pose_setup(
    camera_path: str,
    extrinsics_path: str | None = None,
    *,
    approach: str = "camera",
    depth_offset: float = 0.0,
) -> PoseSetup:
    """A :class:`PoseSetup` from a camera file and an optional extrinsics file
    (:func:`gkdata.camera.read_camera`, :func:`gkdata.camera.read_extrinsics`).

    Raises:
        CameraFileError: a file that cannot be used (naming file, field and value);
        ValueError: an unknown approach or a non-finite offset.
    """
    from gkdata.camera import read_camera, read_extrinsics

    if approach not in APPROACHES:
        raise ValueError(f"approach must be one of {', '.join(APPROACHES)}; got {approach!r}")
    if not np.isfinite(depth_offset):
        raise ValueError(f"depth offset must be a finite number of metres, got {depth_offset!r}")
    cam = read_camera(camera_path)
    t = read_extrinsics(extrinsics_path) if extrinsics_path else None
    return PoseSetup(cam, t, approach, float(depth_offset), str(camera_path), extrinsics_path)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def support_normal(
    camera: Camera,
    depth: npt.ArrayLike | None = None,
    support: SupportPlane | float | np.ndarray | None = None,
) -> np.ndarray:
    """The support surface's unit normal in the camera frame, pointing away from the camera.

    ``support``: a :class:`SupportPlane` fitted on this camera's (undistorted) pixels, a table
    depth (metres: the plane ``z = depth``), a support depth map, or None: a plane fitted with
    :func:`fit_support_plane` to ``depth`` (undistorted first when the camera has distortion).
    An ``inverse_depth`` plane on an undistorted camera's pixels gives the exact normal
    ``(a fx, b fy, a cx + b cy + c)`` (``1 / z = n . (x / z, y / z, 1)``, i.e. ``n . P = 1``);
    any other support is sampled on a 9 x 9 grid of pixels, deprojected and fitted by least squares.

    Raises:
        ValueError: no depth to fit to, or a support with fewer than 3 valid points.
    """
    if support is None:
        if depth is None:
            raise ValueError("support_normal: give a depth image or a support")
        support = fit_support_plane(camera.undistort_depth(depth))
        if support.model == "inverse_depth":
            return _unit(np.array([support.a * camera.fx, support.b * camera.fy, _plane_c(support, camera)]))
    if isinstance(support, SupportPlane) and support.model == "inverse_depth" and not camera.distorted:
        return _unit(np.array([support.a * camera.fx, support.b * camera.fy, _plane_c(support, camera)]))
    if not isinstance(support, (SupportPlane, np.ndarray)):
        return np.array([0.0, 0.0, 1.0])  # a table depth: z = const
    h, w = (support.shape if isinstance(support, np.ndarray) else np.shape(depth))[:2]
    gx, gy = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    z = support_depth_at(support, gx, gy, (h, w))
    ok = np.isfinite(z) & (z > 0)
    if ok.sum() < 3:
        raise ValueError("support_normal: fewer than 3 valid support points")
    n = _plane_fit(camera.deproject(np.stack([gx[ok], gy[ok]], 1), z[ok]))[1]
    return n if n[2] > 0 else -n


def _plane_c(s: SupportPlane, camera: Camera) -> float:
    return s.a * camera.cx + s.b * camera.cy + s.c


def _plane_fit(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Least-squares plane of points (M, 3): (centroid, unit normal, whether the points span a
    plane): the normal is the scatter matrix's eigenvector of the smallest eigenvalue (3x3
    ``eigh``; an SVD of the points would also build an M x M basis nobody needs)."""
    centre = points.mean(0)
    q = points - centre
    vals, vecs = np.linalg.eigh(q.T @ q)  # ascending
    return centre, vecs[:, 0], bool(vals[1] > 1e-18 * max(vals[2], 1e-300))


def _top_surface(points: np.ndarray, a: np.ndarray, top_band: float) -> tuple[np.ndarray, float] | float:
    """The top surface of ``points`` (M, 3) seen along ``a``: ``(n, k)`` of the plane
    ``n . X = k`` fitted to the points within ``top_band`` of the 5th percentile of ``X . a``,
    with ``n . a > 0``; or, when no plane fits, that band's median ``X . a`` (a level surface)."""
    s = points @ a
    top = points[s <= np.percentile(s, 5) + top_band]
    level = float(np.median(top @ a))
    if len(top) < 3:
        return level
    centre, n, flat = _plane_fit(top)
    if not flat:  # on a line: no plane
        return level
    n = n if n @ a > 0 else -n
    # one refit on the points near the plane: a rim of a side face or of the table is dropped
    res = np.abs((top - centre) @ n)
    near = top[res <= max(0.002, 3.0 * float(np.median(res)))]
    if len(near) >= 3 and len(near) < len(top):
        centre, n2, flat = _plane_fit(near)
        if flat:
            n = n2 if n2 @ a > 0 else -n2
    if n @ a < 0.2:  # a wall seen edge-on, not a top: take it as level
        return level
    return n, float(n @ centre)


def _on_surface(
    camera: Camera, uv: np.ndarray, surface: tuple[np.ndarray, float] | float, a: np.ndarray
) -> np.ndarray:
    """Pixels ``(M, 2)`` -> the 3-D points where their rays meet the surface (plane or level)."""
    r = camera.rays(uv)
    n, k = surface if isinstance(surface, tuple) else (a, surface)
    return r * (k / (r @ n))[:, None]


def _pose_of(
    g: np.ndarray,
    depth: np.ndarray,
    camera: Camera,
    a: np.ndarray,
    *,
    top_band: float,
    depth_offset: float,
    samples: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray, float, float] | str:
    """(position, rotation, opening, jaw) of one grasp in the camera frame, or the reason it has none."""
    h_img, w_img = depth.shape
    if not np.isfinite(g).all():
        return POSE_REASONS[0]
    if not (-0.5 <= g[0] < w_img - 0.5 and -0.5 <= g[1] < h_img - 0.5):
        return POSE_REASONS[1]
    xs, ys = rect_grid_points(g[None].astype(np.float64), *samples)
    xs = np.concatenate([xs[0], [g[0]]])
    ys = np.concatenate([ys[0], [g[1]]])
    d = depth_at_points(depth, xs, ys)
    ok = np.isfinite(d) & (d > 0)
    if not ok.any():
        return POSE_REASONS[2]
    surface = _top_surface(camera.deproject(np.stack([xs[ok], ys[ok]], 1), d[ok]), a, top_band)
    t = float(g[4])
    u, v = np.array([np.cos(t), np.sin(t)]), np.array([-np.sin(t), np.cos(t)])
    c = g[:2].astype(np.float64)
    ends = np.stack([c, c - g[2] / 2 * u, c + g[2] / 2 * u, c - g[3] / 2 * v, c + g[3] / 2 * v])
    p_c, p_lm, p_rm, p_j0, p_j1 = _on_surface(camera, ends, surface, a)
    if not np.isfinite([p_c, p_lm, p_rm]).all():
        return POSE_REASONS[2]
    opening_vec = (p_rm - p_lm) - ((p_rm - p_lm) @ a) * a
    opening = float(np.linalg.norm(opening_vec))
    x = opening_vec / opening if opening > 0 else _unit(np.cross(a, np.cross([np.cos(t), np.sin(t), 0.0], a)))
    jaw_vec = (p_j1 - p_j0) - ((p_j1 - p_j0) @ a) * a
    rotation = np.stack([x, np.cross(a, x), a], 1)
    grasp_point = (p_lm + p_rm) / 2  # between the fingertips; projects onto (cx, cy) up to perspective
    return grasp_point + depth_offset * a, rotation, opening, float(np.linalg.norm(jaw_vec))


def grasp_poses(
    grasps: npt.ArrayLike,
    depth: npt.ArrayLike,
    camera: Camera,
    *,
    approach: str = "camera",
    support: SupportPlane | float | np.ndarray | None = None,
    extrinsics: npt.ArrayLike | None = None,
    depth_offset: float = 0.0,
    top_band: float = 0.01,
    samples: tuple[int, int] = (16, 12),
) -> GraspPoses:
    """6-DoF poses of pixel grasps (module docstring: frames, the depth rule, the axes).

    Args:
        grasps: ``(N, 5)`` ``(cx, cy, w, h, theta)`` in the depth image's pixels (CONVENTIONS.md).
        depth: ``(H, W)`` metres along the optical axis, NaN (or <= 0) invalid; the image the
            camera's intrinsics describe (distorted, when the camera has distortion).
        camera: the intrinsics (:func:`gkdata.camera.read_camera`).
        approach: ``camera`` (along the optical axis) or ``table`` (against the support plane's
            normal, :func:`support_normal`).
        support: for ``table``: a support the caller has (see :func:`support_normal`); None fits
            one to ``depth``.
        extrinsics: ``T_base_camera`` 4x4; given, the poses are in the robot base frame.
        depth_offset: metres along the approach added to the top-surface point (positive = deeper).
        top_band: metres: the points within this of the highest part between the fingers are its
            top surface.
        samples: grid points (along the opening, along the jaw) sampled between the fingers.

    Returns:
        :class:`GraspPoses`.

    Raises:
        ValueError: an unknown approach, a depth that is not (H, W), a bad transform, or (for
            ``table``) no support plane in the depth.
    """
    if approach not in APPROACHES:
        raise ValueError(f"approach must be one of {', '.join(APPROACHES)}; got {approach!r}")
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must be (H, W); got shape {d.shape}")
    g = as_grasps(grasps).astype(np.float64)
    a = support_normal(camera, d, support) if approach == "table" else np.array([0.0, 0.0, 1.0])
    n = len(g)
    pos, rot = np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    opening, jaw = np.full(n, np.nan), np.full(n, np.nan)
    reason = []
    for i in range(n):
        r = _pose_of(g[i], d, camera, a, top_band=top_band, depth_offset=depth_offset, samples=samples)
        if isinstance(r, str):
            reason.append(r)
            continue
        pos[i], rot[i], opening[i], jaw[i] = r
        reason.append("")
    valid = np.array([r == "" for r in reason], bool)
    quat = np.full((n, 4), np.nan)
    if valid.any():
        quat[valid] = matrix_to_quaternion(rot[valid])
    poses = GraspPoses(pos, rot, quat, opening, jaw, valid, tuple(reason), "camera", approach)
    return poses if extrinsics is None else poses.in_base(extrinsics)


def project_poses(poses: GraspPoses, camera: Camera, extrinsics: npt.ArrayLike | None = None) -> np.ndarray:
    """The pixel grasps ``(N, 5)`` float64 that poses project to (NaN rows where a pose is invalid):
    the fingertips ``p -+ opening/2 x`` give ``lm`` and ``rm`` (so ``c``, ``w`` and ``theta``), the
    jaw's ends ``p -+ jaw/2 y`` give ``h``. Base-frame poses need the ``extrinsics`` they were
    made with. It inverts :func:`grasp_poses` exactly where the surface between the fingers is
    orthogonal to the approach (``table`` on a level top); otherwise to within the tilt's
    perspective (tests/test_pose.py)."""
    pos, rot = poses.position, poses.rotation
    if poses.frame == "base":
        if extrinsics is None:
            raise ValueError("project_poses: base-frame poses need the extrinsics they were made with")
        t = np.linalg.inv(check_transform(extrinsics))
        pos = pos @ t[:3, :3].T + t[:3, 3]
        rot = t[:3, :3] @ rot
    x, y = rot[:, :, 0], rot[:, :, 1]
    half_w, half_h = poses.opening_m[:, None] / 2, poses.jaw_m[:, None] / 2
    lm, rm = camera.project(pos - half_w * x), camera.project(pos + half_w * x)
    j0, j1 = camera.project(pos - half_h * y), camera.project(pos + half_h * y)
    d = rm - lm
    theta = np.remainder(np.arctan2(d[:, 1], d[:, 0]) + np.pi / 2, np.pi) - np.pi / 2
    out = np.stack(
        [
            (lm[:, 0] + rm[:, 0]) / 2,
            (lm[:, 1] + rm[:, 1]) / 2,
            np.linalg.norm(d, axis=1),
            np.linalg.norm(j1 - j0, axis=1),
            theta,
        ],
        1,
    )
    out[~poses.valid] = np.nan
    return out
