"""Grasp poses (gknet.pick.pose) on scenes ray-cast through a known camera: boxes standing on a
tilted table, with and without lens distortion. The pixel grasp of each box is made by projecting
its known 3-D top edge midpoints with OpenCV's forward model (cv2.projectPoints); the depth image is
rendered from rays OpenCV's cv2.undistortPoints gives for every pixel centre. The recovered pose
must match the box: position within 2 mm, opening within 2 mm, closing axis within 1 degree."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from gkdata.camera import Camera, matrix_to_quaternion, quaternion_to_matrix
from gknet.pick.pose import grasp_poses, project_poses, support_normal
from gknet.pick.support import fit_support_plane

W, H = 640, 480
PINHOLE = Camera(580.0, 585.0, 318.5, 241.0, W, H, None, "test")
DISTORTED = Camera(580.0, 585.0, 318.5, 241.0, W, H, (-0.18, 0.06, 0.0012, -0.0008, -0.01), "test")


def rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    r = np.eye(3)
    r[i, i] = r[j, j] = c
    r[i, j], r[j, i] = -s, s
    return r


class Scene:
    """A table plane through (0, 0.02, 0.75) tilted 22 deg about x and 9 about y, and boxes on it.

    ``up`` is the table normal towards the camera. Each box: (centre on the table (u, v) in table
    coordinates, size (lx, ly, lz), yaw about the normal, degrees)."""

    def __init__(self, boxes: list[tuple[tuple[float, float], tuple[float, float, float], float]]) -> None:
        self.table_rot = rot("y", 9.0) @ rot("x", -22.0)  # columns: table x, table y, normal away from camera
        self.origin = np.array([0.0, 0.02, 0.75])
        self.up = -self.table_rot[:, 2]
        self.boxes = []
        for (bu, bv), size, yaw in boxes:
            r = self.table_rot @ rot("z", yaw)
            base = self.origin + bu * self.table_rot[:, 0] + bv * self.table_rot[:, 1]
            centre = base + self.up * size[2] / 2
            self.boxes.append((centre, r, np.asarray(size)))

    def render(self, camera: Camera) -> np.ndarray:
        """Depth (z) of every pixel centre, ray-cast: table plane and the boxes (slab test)."""
        key = (camera, id(self))
        if key not in _RENDERS:
            _RENDERS[key] = self._render(camera)
        return _RENDERS[key]

    def _render(self, camera: Camera) -> np.ndarray:
        uv = np.stack(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)), -1)
        flat = uv.reshape(-1, 1, 2)
        if camera.distorted:
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-14)
            xy = cv2.undistortPoints(flat, camera.K, np.asarray(camera.dist), R=None, P=None, criteria=crit)[
                :, 0
            ]
        else:
            xy = np.stack(
                [(flat[:, 0, 0] - camera.cx) / camera.fx, (flat[:, 0, 1] - camera.cy) / camera.fy], 1
            )
        rays = np.concatenate([xy, np.ones((len(xy), 1))], 1)  # z = 1: t is the depth
        n = self.table_rot[:, 2]
        t_best = (n @ self.origin) / (rays @ n)
        for centre, r, size in self.boxes:
            o = r.T @ (-centre)
            d = rays @ r  # ray directions in box coordinates
            with np.errstate(divide="ignore", invalid="ignore"):
                t1 = (-size / 2 - o) / d
                t2 = (size / 2 - o) / d
            near = np.nanmax(np.minimum(t1, t2), axis=1)
            far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (near <= far) & (near > 0)
            t_best = np.where(hit & (near < t_best), near, t_best)
        return t_best.reshape(H, W).astype(np.float32)

    def truth(self, i: int) -> dict[str, np.ndarray]:
        """The grasp across box i's x extent on its top face: edge midpoints, centre, axes."""
        centre, r, size = self.boxes[i]
        top = centre + self.up * size[2] / 2
        ex, ey = r[:, 0], r[:, 1]
        return {
            "top": top,
            "left": top - ex * size[0] / 2,
            "right": top + ex * size[0] / 2,
            "jaw0": top - ey * size[1] / 4,
            "jaw1": top + ey * size[1] / 4,
        }

    def pixel_grasp(self, i: int, camera: Camera) -> np.ndarray:
        """(cx, cy, w, h, theta) of the truth, projected with cv2.projectPoints (lm the left one)."""
        t = self.truth(i)
        pts = np.stack([t["left"], t["right"], t["jaw0"], t["jaw1"]])
        dist = np.asarray(camera.dist) if camera.distorted else np.zeros(5)
        px = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), camera.K, dist)[0][:, 0]
        lm, rm = (px[0], px[1]) if px[0, 0] <= px[1, 0] else (px[1], px[0])
        d = rm - lm
        theta = (math.atan2(d[1], d[0]) + math.pi / 2) % math.pi - math.pi / 2
        c = (lm + rm) / 2
        return np.array([c[0], c[1], np.linalg.norm(d), np.linalg.norm(px[3] - px[2]), theta], np.float32)


_RENDERS: dict[tuple[Camera, int], np.ndarray] = {}

SCENE = [
    ((-0.08, -0.05), (0.06, 0.10, 0.05), 20.0),
    ((0.07, 0.04), (0.05, 0.07, 0.08), -35.0),
    ((0.0, 0.09), (0.08, 0.05, 0.03), 80.0),
]


_SCENE = Scene(SCENE)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("approach", ["camera", "table"])
def test_poses_of_boxes_on_a_tilted_table(camera: Camera, approach: str) -> None:
    scene = _SCENE
    depth = scene.render(camera)
    grasps = np.stack([scene.pixel_grasp(i, camera) for i in range(len(SCENE))])
    poses = grasp_poses(grasps, depth, camera, approach=approach)
    assert poses.valid.all() and poses.frame == "camera"
    errors = []
    for i in range(len(SCENE)):
        t = scene.truth(i)
        a = np.array([0.0, 0.0, 1.0]) if approach == "camera" else -scene.up
        span = t["right"] - t["left"]
        if span[0] < 0:  # the truth's left point projects to the right: lm is the other one
            span = -span
        x_true = span - (span @ a) * a
        rz = poses.rotation[i]
        pos_err = np.linalg.norm(poses.position[i] - t["top"])
        open_err = abs(poses.opening_m[i] - np.linalg.norm(x_true))
        axis_err = math.degrees(math.acos(np.clip(rz[:, 0] @ x_true / np.linalg.norm(x_true), -1, 1)))
        errors.append((pos_err, open_err, axis_err))
        assert pos_err < 0.002, (i, pos_err)
        assert open_err < 0.002, (i, open_err)
        assert axis_err < 1.0, (i, axis_err)  # signed: x points from lm to rm
        assert angle_deg(rz[:, 2], a) < 1.0
        # a proper rotation, y = z x x, and the quaternion is the same rotation
        assert np.allclose(rz.T @ rz, np.eye(3), atol=1e-9) and np.linalg.det(rz) == pytest.approx(1.0)
        assert np.allclose(rz[:, 1], np.cross(rz[:, 2], rz[:, 0]), atol=1e-9)
        assert np.allclose(quaternion_to_matrix(poses.quaternion[i]), rz, atol=1e-9)
    print(approach, camera.distorted, "max errors (m, m, deg):", np.max(errors, axis=0))


def test_table_normal_is_the_tables_both_ways() -> None:
    scene = _SCENE
    for camera in (PINHOLE, DISTORTED):
        depth = scene.render(camera)
        n = support_normal(camera, depth)
        assert angle_deg(n, scene.up) < 0.1 and n[2] > 0  # away from the camera
    # a plane already fitted on the undistorted camera's pixels gives the same normal exactly
    depth = scene.render(PINHOLE)
    plane = fit_support_plane(depth)
    assert angle_deg(support_normal(PINHOLE, depth, plane), scene.up) < 0.1
    assert np.allclose(support_normal(PINHOLE, depth, 0.8), [0, 0, 1])


@pytest.mark.parametrize("camera", [PINHOLE, DISTORTED], ids=["pinhole", "distorted"])
def test_pose_projects_back_to_the_pixel_grasp(camera: Camera) -> None:
    scene = _SCENE
    depth = scene.render(camera)
    grasps = np.stack([scene.pixel_grasp(i, camera) for i in range(len(SCENE))])
    # table approach on tops parallel to the table: lm, rm and so c, w, theta come back exactly
    back = project_poses(grasp_poses(grasps, depth, camera, approach="table"), camera)
    assert np.abs(back[:, :2] - grasps[:, :2]).max() < 0.05
    assert np.abs(back[:, 2] - grasps[:, 2]).max() < 0.05
    assert np.abs(back[:, 3] / grasps[:, 3] - 1).max() < 0.02  # the jaw's ends are taken about c, not p
    assert np.degrees(np.abs(back[:, 4] - grasps[:, 4])).max() < 0.05
    # camera approach on tops tilted by 23 deg: the pose's fingertips p -+ opening/2 x are level (at
    # p's depth), the surface points behind lm and rm are not: w comes back within the tilt's
    # perspective (|dz| / z ~ 2 % per end here), c within a pixel
    back = project_poses(grasp_poses(grasps, depth, camera, approach="camera"), camera)
    assert np.abs(back[:, :2] - grasps[:, :2]).max() < 1.0
    assert np.abs(back[:, 2] / grasps[:, 2] - 1).max() < 0.08
    assert np.degrees(np.abs(back[:, 4] - grasps[:, 4])).max() < 1.0


def test_extrinsics_move_the_pose_to_the_base_frame_and_back() -> None:
    scene = _SCENE
    depth = scene.render(PINHOLE)
    grasps = np.stack([scene.pixel_grasp(i, PINHOLE) for i in range(len(SCENE))])
    t = np.eye(4)
    t[:3, :3] = rot("z", 90) @ rot("x", 180)
    t[:3, 3] = [0.4, -0.1, 0.9]
    cam = grasp_poses(grasps, depth, PINHOLE, approach="table")
    base = grasp_poses(grasps, depth, PINHOLE, approach="table", extrinsics=t)
    assert base.frame == "base"
    assert np.allclose(base.position, cam.position @ t[:3, :3].T + t[:3, 3])
    assert np.allclose(base.rotation, t[:3, :3] @ cam.rotation)
    assert np.allclose(base.opening_m, cam.opening_m)
    assert np.allclose(project_poses(base, PINHOLE, t), project_poses(cam, PINHOLE), atol=1e-9)
    with pytest.raises(ValueError, match="need the extrinsics"):
        project_poses(base, PINHOLE)


def test_depth_offset_moves_along_the_approach_and_rejections_are_named() -> None:
    scene = _SCENE
    depth = scene.render(PINHOLE)
    g = scene.pixel_grasp(0, PINHOLE)
    p0 = grasp_poses(g[None], depth, PINHOLE, approach="table")
    p1 = grasp_poses(g[None], depth, PINHOLE, approach="table", depth_offset=0.015)
    assert np.allclose(p1.position[0] - p0.position[0], 0.015 * p0.rotation[0][:, 2])
    holes = depth.copy()
    holes[:] = np.nan
    bad = np.array([g, [np.nan, 1, 2, 3, 0], [W + 10, 5, 10, 5, 0]], np.float32)
    p = grasp_poses(bad, holes, PINHOLE)
    assert p.reason == ("no_depth_between_fingers", "not_finite", "outside_image")
    assert p.as_dict(0) is None and not p.valid.any()
    with pytest.raises(ValueError, match="approach must be"):
        grasp_poses(bad, depth, PINHOLE, approach="side")


def test_quaternion_round_trip_near_half_turns() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q[:50, 3] = 1e-4  # near half turns: w ~ 0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    assert np.allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-9)
