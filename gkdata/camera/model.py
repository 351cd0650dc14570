"""The pinhole camera (with optional OpenCV distortion) and the camera -> robot base transform.

Frames as ``../shared/CONVENTIONS.md`` ("3-D grasp poses"): the camera frame is the optical frame
of OpenCV / ROS (x right, y down, z forward along the optical axis, metres); a pixel ``(u, v)`` at
depth ``z`` (the depth image's value: distance along z) deprojects to
``((u - cx) z / fx, (v - cy) z / fy, z)`` after undistortion. Pixel coordinates are those of the
grasp convention (integers are pixel centres), which are OpenCV's.

numpy + OpenCV only (``cv2.undistortPoints``, ``cv2.projectPoints``, ``cv2.initUndistortRectifyMap``).

The model has no skew: OpenCV's ``undistortPoints`` and ``projectPoints`` ignore ``K[0][1]``, so a
camera file with a skew term is refused (:mod:`gkdata.camera.files`) rather than half used.
:meth:`Camera.check_over_image` checks, for an image size, that the principal point lies inside the
image or at most :data:`PRINCIPAL_POINT_MARGIN` of its size outside, and that the distortion can be
inverted over the whole image (a round trip on a grid within :data:`ROUND_TRIP_TOLERANCE_PX`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from gkdata.inputs import excerpt

__all__ = ["Camera", "check_transform", "PRINCIPAL_POINT_MARGIN", "ROUND_TRIP_TOLERANCE_PX"]

#: how far outside the image the principal point may lie, as a share of the image's width / height
#: (real cameras are within a few per cent of the centre; 10 % leaves room for an off-centre crop)
PRINCIPAL_POINT_MARGIN = 0.10
#: the largest pixel error of undistort-then-distort on a grid over the image; a model past it cannot be
#: inverted there (its iterative undistortion does not converge, or the lens model folds over)
ROUND_TRIP_TOLERANCE_PX = 0.1
#: grid points per side of that round trip
ROUND_TRIP_GRID = 33


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one camera.

    Args:
        fx, fy: focal lengths, pixels (> 0).
        cx, cy: principal point, pixels.
        width, height: image size in pixels, or None when the file did not say.
        dist: OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])`` (ROS
            ``plumb_bob`` is the first five, ``rational_polynomial`` all eight), or None (or all
            zeros) for an undistorted image.
        source: where the intrinsics came from (a file name or ``"options"``), for messages.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int | None = None
    height: int | None = None
    dist: tuple[float, ...] | None = None
    source: str = "camera"

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"{self.source}: {name} must be a finite number, got {excerpt(v)}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"{self.source}: fx and fy must be > 0, got fx={self.fx!r}, fy={self.fy!r}")
        if self.dist is not None and len(self.dist) not in (4, 5, 8):
            raise ValueError(f"{self.source}: dist must have 4, 5 or 8 coefficients, got {len(self.dist)}")
        if self.dist is not None and not all(
            isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) for c in self.dist
        ):
            raise ValueError(f"{self.source}: dist must be finite numbers, got {excerpt(self.dist)}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
                raise ValueError(
                    f"{self.source}: {name} must be a whole number of pixels > 0, got {excerpt(v)}"
                )

    def check_over_image(self, width: int | None = None, height: int | None = None) -> None:
        """Check the intrinsics over an image of ``width`` x ``height`` pixels (default: the camera's
        own size; nothing is checked when neither is known).

        * the principal point lies inside the image, or at most :data:`PRINCIPAL_POINT_MARGIN` of
          its width (height) outside it (pixel centres are integers: the image spans
          ``[-0.5, width - 0.5]``);
        * with distortion: pixels on a :data:`ROUND_TRIP_GRID`-square grid over the whole image
          (corners included) undistorted (:meth:`normalised`) and distorted again (:meth:`project`)
          come back within :data:`ROUND_TRIP_TOLERANCE_PX`, and the undistorted grid keeps its
          order (no fold: each row's x and each column's y still increase).

        Raises:
            ValueError: naming the camera's source, the numbers and the limit.
        """
        w = self.width if width is None else width
        h = self.height if height is None else height
        if w is None or h is None:
            return
        for name, c, size in (("cx", self.cx, w), ("cy", self.cy, h)):
            lo, hi = -0.5 - PRINCIPAL_POINT_MARGIN * size, size - 0.5 + PRINCIPAL_POINT_MARGIN * size
            if not lo <= c <= hi:
                raise ValueError(
                    f"{self.source}: the principal point {name} = {c:g} is outside the {w}x{h} image by more "
                    f"than {PRINCIPAL_POINT_MARGIN:.0%} of its size (allowed {lo:g} .. {hi:g})"
                )
        if not self.distorted:
            return
        n = ROUND_TRIP_GRID
        gx, gy = np.meshgrid(np.linspace(0.0, w - 1.0, n), np.linspace(0.0, h - 1.0, n))
        grid = np.stack([gx, gy], -1)  # (n, n, 2)
        und = self.normalised(grid)
        back = self.project(np.concatenate([und, np.ones((n, n, 1))], -1))
        err = np.linalg.norm(back - grid, axis=-1)
        if not np.isfinite(err).all() or float(err.max()) > ROUND_TRIP_TOLERANCE_PX:
            bad = np.where(np.isfinite(err), err, np.inf)
            i = np.unravel_index(int(np.argmax(bad)), err.shape)
            miss = "no finite point" if not np.isfinite(bad[i]) else f"a point {bad[i]:.3g} px off"
            why = (
                f"undistorting then distorting pixel ({grid[i][0]:.0f}, {grid[i][1]:.0f}) gives {miss} "
                f"(limit {ROUND_TRIP_TOLERANCE_PX} px)"
            )
        elif not ((np.diff(und[..., 0], axis=1) > 0).all() and (np.diff(und[..., 1], axis=0) > 0).all()):
            why = "the undistorted pixel grid folds over (neighbouring pixels undistort out of order)"
        else:
            return
        raise ValueError(
            f"{self.source}: the distortion {excerpt(list(self.dist or ()), 80)} cannot be inverted over "
            f"the {w}x{h} image: {why}"
        )

    @property
    def K(self) -> np.ndarray:
        """The 3x3 intrinsic matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def distorted(self) -> bool:
        """True when the camera has non-zero distortion coefficients."""
        return self.dist is not None and any(c != 0 for c in self.dist)

    def _dist(self) -> np.ndarray:
        return np.asarray(self.dist if self.distorted else (), np.float64)

    def normalised(self, uv: npt.ArrayLike) -> np.ndarray:
        """Pixels ``(..., 2)`` -> normalised image coordinates ``(x / z, y / z)`` ``(..., 2)`` float64,
        undistorted (``cv2.undistortPoints``, iterative) when the camera has distortion."""
        p = np.asarray(uv, np.float64)
        shape = p.shape
        flat = p.reshape(-1, 2)
        if not self.distorted:
            out = np.stack([(flat[:, 0] - self.cx) / self.fx, (flat[:, 1] - self.cy) / self.fy], 1)
            return out.reshape(shape)
        ok = np.isfinite(flat).all(axis=1)
        out = np.full_like(flat, np.nan)
        if ok.any():
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            und = cv2.undistortPoints(
                flat[ok][:, None, :], self.K, self._dist(), R=None, P=None, criteria=crit
            )
            out[ok] = und[:, 0, :]
        return out.reshape(shape)

    def rays(self, uv: npt.ArrayLike) -> np.ndarray:
        """Pixels ``(..., 2)`` -> rays ``(..., 3)`` ``(x / z, y / z, 1)`` (unit z, not unit length)."""
        n = self.normalised(uv)
        return np.concatenate([n, np.ones(n.shape[:-1] + (1,))], axis=-1)

    def deproject(self, uv: npt.ArrayLike, depth: npt.ArrayLike) -> np.ndarray:
        """Pixels ``(..., 2)`` at depths ``(...)`` (metres along z) -> camera-frame points ``(..., 3)``."""
        z = np.asarray(depth, np.float64)
        return self.rays(uv) * z[..., None]

    def project(self, points: npt.ArrayLike) -> np.ndarray:
        """Camera-frame points ``(..., 3)`` (z > 0) -> pixels ``(..., 2)`` float64, distorted when the
        camera has distortion (``cv2.projectPoints``); NaN for points not in front of the camera."""
        p = np.asarray(points, np.float64)
        shape = p.shape[:-1] + (2,)
        flat = p.reshape(-1, 3)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(flat).all(axis=1) & (flat[:, 2] > 0)
        out = np.full((len(flat), 2), np.nan)
        if ok.any():
            if self.distorted:
                proj, _ = cv2.projectPoints(flat[ok], np.zeros(3), np.zeros(3), self.K, self._dist())
                out[ok] = proj[:, 0, :]
            else:
                q = flat[ok]
                out[ok] = np.stack(
                    [self.fx * q[:, 0] / q[:, 2] + self.cx, self.fy * q[:, 1] / q[:, 2] + self.cy], 1
                )
        return out.reshape(shape)

    def undistort_depth(self, depth: npt.ArrayLike) -> np.ndarray:
        """A depth image ``(H, W)`` resampled (nearest pixel, so no depths are blended across edges)
        into the undistorted pinhole image of the same intrinsics ``K``; NaN where no source pixel
        maps. The depth itself is unchanged: distortion moves pixels, not distances along z. For an
        undistorted camera the input is returned as a float32 copy."""
        d = np.asarray(depth, np.float32)
        if d.ndim != 2:
            raise ValueError(f"depth must be (H, W); got shape {d.shape}")
        if not self.distorted:
            return d.copy()
        h, w = d.shape
        mx, my = cv2.initUndistortRectifyMap(self.K, self._dist(), None, self.K, (w, h), cv2.CV_32FC1)
        return cv2.remap(
            d,
            mx,
            my,
            interpolation=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=float("nan"),
        )

    def as_dict(self) -> dict[str, object]:
        """JSON-able: ``fx, fy, cx, cy, width, height, dist, source``."""
        return {
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "width": self.width,
            "height": self.height,
            "dist": None if self.dist is None else [float(c) for c in self.dist],
            "source": self.source,
        }


def check_transform(matrix: npt.ArrayLike, source: str = "extrinsics", tolerance: float = 1e-4) -> np.ndarray:
    """A 4x4 rigid transform (``T_base_camera``: a camera-frame point ``p`` is at
    ``T @ [p, 1]`` in the base frame) as float64, after checking it: finite, last row
    ``[0, 0, 0, 1]``, the rotation block orthonormal with determinant +1 (within ``tolerance``).

    Raises:
        ValueError: naming ``source`` and what is wrong.
    """
    t = np.asarray(matrix, np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"{source}: expected a 4x4 matrix, got shape {t.shape}")
    if not np.isfinite(t).all():
        raise ValueError(f"{source}: the matrix holds a non-finite value")
    if not np.allclose(t[3], [0, 0, 0, 1], atol=tolerance):
        raise ValueError(f"{source}: the last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    r = t[:3, :3]
    err = float(np.abs(r.T @ r - np.eye(3)).max())
    if err > tolerance or np.linalg.det(r) < 0:
        raise ValueError(
            f"{source}: the rotation block is not a rotation (|R^T R - I| = {err:.2g}, det {np.linalg.det(r):.4f})"
        )
    return t
