"""Camera files: intrinsics (a ROS ``camera_info`` YAML or a small JSON / YAML) and extrinsics.

Every file is read under a 1 MB cap with ``yaml.safe_load`` (JSON is YAML, so one loader reads
both) and then checked field by field; what cannot be used raises :class:`CameraFileError` naming
the file, the field and the value.

Intrinsics, either form (chosen by the keys present):

* ROS ``camera_info``: the calibration file that ``camera_calibration`` writes (``image_width``,
  ``image_height``, ``camera_matrix: {rows, cols, data}``, ``distortion_model``,
  ``distortion_coefficients: {data}``, ``projection_matrix: {data}``) or a ``CameraInfo`` message
  as ``rostopic echo`` / ``ros2 topic echo`` print it (``width``, ``height``, ``K`` / ``k``,
  ``D`` / ``d``, ``P`` / ``p``, ``distortion_model``; other keys such as ``header`` are ignored).
  ``K`` (9 numbers, row-major) gives fx, fy, cx, cy and the distortion applies (the raw image);
  when ``K`` is absent or all zeros, ``P`` (12 numbers) gives them and the image is taken as
  rectified (no distortion). ``distortion_model``: ``plumb_bob`` (5 coefficients k1 k2 p1 p2 k3,
  OpenCV's order) or ``rational_polynomial`` (8); an empty ``D`` means none. ``width`` and
  ``height`` are required and must be positive.
* simple: ``{fx, fy, cx, cy}`` numbers, optional ``dist`` (4, 5 or 8 OpenCV coefficients),
  optional ``width`` and ``height``; no other keys.

Extrinsics ``T_base_camera`` (a camera-frame point ``p`` is at ``T @ [p, 1]`` in the robot base
frame): a 4x4 list of rows, or a mapping with ``T_base_camera`` (4x4 rows or 16 numbers row-major),
or a mapping with ``translation`` ``[x, y, z]`` (metres) and ``rotation`` ``[x, y, z, w]`` (a
quaternion; either may also be a mapping ``{x, y, z[, w]}``, as ROS ``tf`` prints a transform).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gkdata.camera.model import Camera, check_transform
from gkdata.camera.rotation import quaternion_to_matrix

__all__ = ["CameraFileError", "read_camera", "camera_from_dict", "read_extrinsics", "extrinsics_from_doc"]

#: the cap on a camera or extrinsics file's size
MAX_BYTES = 1 << 20
_SIMPLE_KEYS = ("fx", "fy", "cx", "cy", "dist", "width", "height")
_DIST_COUNTS = {"plumb_bob": 5, "rational_polynomial": 8}


class CameraFileError(ValueError):
    """A camera or extrinsics file that cannot be used; the message names file, field and value."""


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def _load(path: str | Path, what: str) -> Any:
    from gkdata.inputs import InputTooLargeError, read_capped

    p = Path(path)
    try:
        text = read_capped(p, MAX_BYTES, what=what).decode("utf-8").lstrip("\ufeff")
    except InputTooLargeError as exc:
        raise CameraFileError(str(exc)) from None
    except OSError as exc:
        raise CameraFileError(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise CameraFileError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    try:  # all documents: `rostopic echo` ends a message with a document marker '---'
        docs = [d for d in yaml.safe_load_all(text) if d is not None]
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise CameraFileError(f"{p}{where}: not valid YAML / JSON ({problem})") from None
    if len(docs) > 1:
        raise CameraFileError(f"{p}: {len(docs)} YAML documents; a {what} holds one")
    return docs[0] if docs else None


def _number(src: str, field: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise CameraFileError(f"{src}: {field} must be a finite number, got {_show(v)}")
    return float(v)


def _numbers(src: str, field: str, v: Any, counts: tuple[int, ...]) -> list[float]:
    if isinstance(v, dict) and "data" in v:  # camera_calibration's {rows, cols, data}
        field, v = f"{field}.data", v["data"]
    if not isinstance(v, list) or len(v) not in counts:
        want = " or ".join(str(c) for c in counts)
        got = f"{len(v)} values" if isinstance(v, list) else _show(v)
        raise CameraFileError(f"{src}: {field} must be a list of {want} numbers, got {got}")
    return [_number(src, f"{field}[{i}]", x) for i, x in enumerate(v)]


def _size(src: str, field: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise CameraFileError(f"{src}: {field} must be a whole number of pixels > 0, got {_show(v)}")
    return v


def _first(doc: dict[str, Any], *keys: str) -> tuple[str, Any] | None:
    for k in keys:
        if k in doc and doc[k] is not None:
            return k, doc[k]
    return None


def _ros_distortion(src: str, doc: dict[str, Any]) -> tuple[float, ...] | None:
    d = _first(doc, "distortion_coefficients", "D", "d")
    coeffs = [] if d is None else _numbers(src, d[0], d[1], tuple(range(0, 15)))
    model = doc.get("distortion_model")
    if not coeffs or not any(coeffs):
        return None
    if model not in _DIST_COUNTS:
        raise CameraFileError(
            f"{src}: distortion_model {_show(model)} is not supported (plumb_bob or rational_polynomial)"
        )
    if len(coeffs) != _DIST_COUNTS[model]:
        raise CameraFileError(
            f"{src}: {d[0]}: {model} takes {_DIST_COUNTS[model]} coefficients, got {len(coeffs)}"
        )
    return tuple(coeffs)


def _ros_camera(src: str, doc: dict[str, Any]) -> Camera:
    w = _first(doc, "image_width", "width")
    h = _first(doc, "image_height", "height")
    if w is None or h is None:
        raise CameraFileError(f"{src}: a camera_info needs width and height (image_width, image_height)")
    width, height = _size(src, w[0], w[1]), _size(src, h[0], h[1])
    k = _first(doc, "camera_matrix", "K", "k")
    kv = _numbers(src, k[0], k[1], (9,)) if k is not None else None
    if kv is not None and any(kv):
        fx, cx, fy, cy, dist = kv[0], kv[2], kv[4], kv[5], _ros_distortion(src, doc)
        field = k[0]
    else:
        p = _first(doc, "projection_matrix", "P", "p")
        if p is None:
            raise CameraFileError(f"{src}: neither K (camera_matrix) nor P (projection_matrix) is given")
        pv = _numbers(src, p[0], p[1], (12,))
        fx, cx, fy, cy, dist = pv[0], pv[2], pv[5], pv[6], None
        field = p[0]
    if fx <= 0 or fy <= 0:
        raise CameraFileError(f"{src}: {field}: fx and fy must be > 0, got fx={fx:g}, fy={fy:g}")
    return Camera(fx, fy, cx, cy, width, height, dist, src)


def camera_from_dict(doc: Any, source: str = "<camera>") -> Camera:
    """A :class:`Camera` from a loaded camera document (module docstring: either form).

    Raises:
        CameraFileError: naming ``source``, the field and the value.
    """
    if not isinstance(doc, dict):
        raise CameraFileError(f"{source}: expected a mapping of camera fields, got {_show(doc)}")
    if "fx" not in doc:
        if _first(doc, "camera_matrix", "K", "k", "projection_matrix", "P", "p") is None:
            raise CameraFileError(
                f"{source}: not a camera file: no fx / fy / cx / cy, no K and no P (keys: {sorted(map(str, doc))[:10]})"
            )
        return _ros_camera(source, doc)
    extra = sorted(str(k) for k in doc if k not in _SIMPLE_KEYS)
    if extra:
        raise CameraFileError(f"{source}: unknown field {extra[0]!r}; known: {', '.join(_SIMPLE_KEYS)}")
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in doc]
    if missing:
        raise CameraFileError(f"{source}: {missing[0]} is missing (fx, fy, cx, cy are required)")
    vals = {k: _number(source, k, doc[k]) for k in ("fx", "fy", "cx", "cy")}
    for k in ("fx", "fy"):
        if vals[k] <= 0:
            raise CameraFileError(f"{source}: {k} must be > 0, got {_show(doc[k])}")
    dist = doc.get("dist")
    coeffs = None if dist is None else tuple(_numbers(source, "dist", dist, (4, 5, 8)))
    size = {k: None if doc.get(k) is None else _size(source, k, doc[k]) for k in ("width", "height")}
    return Camera(
        vals["fx"], vals["fy"], vals["cx"], vals["cy"], size["width"], size["height"], coeffs, source
    )


def read_camera(path: str | Path) -> Camera:
    """The intrinsics in a camera file (module docstring: ROS ``camera_info`` YAML, or the simple
    ``{fx, fy, cx, cy[, dist]}`` as JSON or YAML).

    Raises:
        CameraFileError: unreadable, over 1 MB, not YAML / JSON, or a field that cannot be used.
    """
    return camera_from_dict(_load(path, "camera file"), str(path))


def _vector(src: str, field: str, v: Any, names: str) -> list[float]:
    if isinstance(v, dict):
        missing = [c for c in names if c not in v]
        if missing:
            raise CameraFileError(f"{src}: {field}.{missing[0]} is missing")
        return [_number(src, f"{field}.{c}", v[c]) for c in names]
    return _numbers(src, field, v, (len(names),))


def extrinsics_from_doc(doc: Any, source: str = "<extrinsics>") -> np.ndarray:
    """``T_base_camera`` (4x4 float64) from a loaded extrinsics document (module docstring).

    Raises:
        CameraFileError: naming ``source``, the field and the value (not 4x4, not rigid, ...).
    """
    field = "the matrix"
    if isinstance(doc, dict) and "T_base_camera" in doc:
        field, m = "T_base_camera", doc["T_base_camera"]
    elif isinstance(doc, dict) and ("translation" in doc or "rotation" in doc):
        if "translation" not in doc or "rotation" not in doc:
            raise CameraFileError(f"{source}: give both translation and rotation")
        t = _vector(source, "translation", doc["translation"], "xyz")
        q = _vector(source, "rotation", doc["rotation"], "xyzw")
        if not any(q):
            raise CameraFileError(f"{source}: rotation is the zero quaternion")
        m = np.eye(4)
        m[:3, :3] = quaternion_to_matrix(q)
        m[:3, 3] = t
        return m
    elif isinstance(doc, list):
        m = doc
    else:
        raise CameraFileError(
            f"{source}: expected a 4x4 matrix, T_base_camera, or translation + rotation; got {_show(doc)}"
        )
    if isinstance(m, list) and len(m) == 4 and all(isinstance(r, list) for r in m):
        rows = [_numbers(source, f"{field}[{i}]", r, (4,)) for i, r in enumerate(m)]
    else:
        rows = np.reshape(_numbers(source, field, m, (16,)), (4, 4)).tolist()
    try:
        return check_transform(rows, f"{source}: {field}")
    except ValueError as exc:
        raise CameraFileError(str(exc)) from None


def read_extrinsics(path: str | Path) -> np.ndarray:
    """``T_base_camera`` from an extrinsics file (YAML or JSON; module docstring).

    Raises:
        CameraFileError: unreadable, not YAML / JSON, or not a rigid 4x4 transform.
    """
    return extrinsics_from_doc(_load(path, "extrinsics file"), str(path))
