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
quaternion, unit within :data:`QUATERNION_TOLERANCE` as tf2 requires; the camera within
:data:`MAX_CAMERA_DISTANCE_M` of the base, so a translation in millimetres is refused; either may also be a mapping
``{x, y, z[, w]}``, as ROS ``tf`` prints a transform).

What is checked, beyond the shapes:

* **Reading**: :func:`gkdata.inputs.read_text` (1 MB cap, ``TEXT_CAPS["yaml"]``; regular files and
  pipes only; a UTF-8 BOM removed), then :class:`BoundedSafeLoader`: a document whose aliases
  expand past :data:`MAX_YAML_NODES` nodes (a "billion laughs" bomb: 344 bytes, 10^9 nodes), or
  that refers to itself, is refused before anything walks it; one nesting ``[`` / ``{`` more than
  :data:`MAX_YAML_NESTING` deep is refused before PyYAML parses it (:func:`yaml_nesting`). Messages show values through :func:`gkdata.inputs.excerpt`.
* **Numbers** may be YAML numbers or text that reads as a finite decimal number (YAML 1.1 reads
  ``1e-5`` as a string; ``'500'`` quoted is taken as 500); ``nan``, ``.inf``, ``1_0`` are not.
* **K** (row-major) is an intrinsic matrix: bottom row ``0 0 1`` (a transposed K, ``[fx, 0, 0,
  0, fy, 0, cx, cy, 1]``, is refused, saying so), ``K[1][0] = 0``, fx, fy > 0, and no skew:
  ``|K[0][1]| <= 1e-6 fx`` (OpenCV's undistortion and projection ignore ``K[0][1]``, so a skew
  could not be applied consistently; calibration tools write 0). ``P`` likewise: ``[fx, 0, cx, Tx;
  0, fy, cy, Ty; 0, 0, 1, 0]``.
* **The image K describes**: a ``CameraInfo`` with ``binning_x`` / ``binning_y`` > 1 or a non-zero
  ``roi`` is refused (K is then the full sensor's, not the image's).
* **Over the image** (when the file gives its size): the principal point and the distortion's
  invertibility, :meth:`gkdata.camera.model.Camera.check_over_image` (principal point inside the
  image or at most 10 % of its size outside; undistort-then-distort round trip on a grid within
  0.1 px). Without a size the same check runs against the depth image
  (:meth:`gknet.pick.pose.PoseSetup.check_image`).
"""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from gkdata.camera.model import Camera, check_transform
from gkdata.camera.rotation import quaternion_to_matrix
from gkdata.inputs import TEXT_CAPS, InputError, excerpt, read_text

__all__ = [
    "BoundedSafeLoader",
    "CameraFileError",
    "MAX_CAMERA_DISTANCE_M",
    "MAX_YAML_NESTING",
    "QUATERNION_TOLERANCE",
    "MAX_YAML_NODES",
    "SKEW_TOLERANCE",
    "read_camera",
    "camera_from_dict",
    "read_extrinsics",
    "extrinsics_from_doc",
    "yaml_nesting",
]

#: the cap on a camera or extrinsics file's size (bytes)
MAX_BYTES = TEXT_CAPS["yaml"]
#: the most nodes a camera or extrinsics document may hold with its aliases expanded (a ROS
#: camera_info holds about 60, an extrinsics file about 25)
MAX_YAML_NODES = 100_000
#: the farthest a camera may be from the robot base, metres (the depth's own bound,
#: :data:`gkdata.camera.depth.PLAUSIBLE_RANGE_M`): past it a translation is taken to be in mm
MAX_CAMERA_DISTANCE_M = 20.0
#: an extrinsics quaternion must have ``| |q|^2 - 1 |`` within this (tf2's own check)
QUATERNION_TOLERANCE = 0.01
#: the deepest nesting of ``[`` / ``{`` a camera or extrinsics file may have (they need 2)
MAX_YAML_NESTING = 32
#: ``|K[0][1]|`` up to this share of fx is taken as no skew (float noise: under 0.001 px at the
#: edge of a 120 degree view)
SKEW_TOLERANCE = 1e-6
_SIMPLE_KEYS = ("fx", "fy", "cx", "cy", "dist", "width", "height")
_DIST_COUNTS = {"plumb_bob": 5, "rational_polynomial": 8}
_DECIMAL = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


class CameraFileError(ValueError):
    """A camera or extrinsics file that cannot be used; the message names file, field and value.
    ``kind``: ``"unreadable"`` (and the other kinds of :class:`gkdata.inputs.InputError`),
    ``"not_yaml"``, ``"duplicate_key"`` (a key given twice, at any level), ``"too_complex"`` (aliases expanding past :data:`MAX_YAML_NODES`, a
    self-reference, too deep), or ``"field"`` (a field that cannot be used)."""

    kind = "field"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


def yaml_nesting(text: str) -> int:
    """The deepest nesting of flow collections (``[`` / ``{``) in YAML ``text``, by one linear scan
    that skips quoted scalars and comments (a bound, checked before PyYAML parses: its pure-Python
    scanner takes time quadratic in that depth, 5 s for 1,000 ``[``)."""
    depth = deepest = 0
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        if c in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif c in "]}":
            depth = max(0, depth - 1)
        elif c == "#" and (i == 0 or text[i - 1] in " \t\r\n"):
            j = text.find("\n", i)
            i = n if j < 0 else j
            continue
        elif c == '"':
            i += 1
            while i < n and text[i] != '"':
                i += 2 if text[i] == "\\" else 1
        elif c == "'" and (i == 0 or text[i - 1] in " \t\r\n[{,:-?"):
            j = i + 1
            while True:  # '' is a quote inside single quotes
                j = text.find("'", j)
                if j < 0 or text[j + 1 : j + 2] != "'":
                    break
                j += 2
            i = n if j < 0 else j
        i += 1
    return deepest


class _TooComplex(yaml.YAMLError):
    """Raised by :class:`BoundedSafeLoader` (a YAMLError, so PyYAML's own handling applies)."""


def _expanded_nodes(root: yaml.Node, limit: int) -> int:
    """Nodes of ``root`` with every alias expanded (each use of an anchored node counted again),
    computed without expanding (once per distinct node, iteratively); raises :class:`_TooComplex`
    past ``limit`` or when a node contains itself."""
    size: dict[int, int] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]

    def children(n: yaml.Node) -> list[yaml.Node]:
        if isinstance(n, yaml.SequenceNode):
            return list(n.value)
        if isinstance(n, yaml.MappingNode):
            return [x for kv in n.value for x in kv]
        return []

    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            total = 1 + sum(size[id(c)] for c in children(node))
            if total > limit:
                raise _TooComplex(f"its aliases expand to more than {limit:,} nodes")
            size[key] = total
            continue
        if key in size:
            continue
        if key in on_path:
            raise _TooComplex("an alias refers to a node that contains it")
        on_path.add(key)
        stack.append((node, True))
        for c in children(node):
            if id(c) in on_path:
                raise _TooComplex("an alias refers to a node that contains it")
            if id(c) not in size:
                stack.append((c, False))
    return size[id(root)]


class _DuplicateKey(yaml.YAMLError):
    """Raised by :class:`BoundedSafeLoader` for a mapping that gives a key twice."""

    def __init__(self, key: Any, line: int, first: int) -> None:
        super().__init__(f"key {key!r} given twice")
        self.key, self.line, self.first = key, line, first


class BoundedSafeLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses, before constructing it, a document whose aliases expand
    past :data:`MAX_YAML_NODES` nodes or that contains itself (``&a [*a]``): the expanded size is
    counted on the composed node graph, once per distinct node, so a billion-laughs bomb costs
    milliseconds. Raises ``yaml.YAMLError``."""

    max_nodes = MAX_YAML_NODES

    def construct_document(self, node: yaml.Node) -> Any:
        _expanded_nodes(node, self.max_nodes)
        return super().construct_document(node)

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> Any:
        """A mapping, refused (:class:`_DuplicateKey`) when it gives a key twice, at any level,
        in YAML or JSON form (PyYAML keeps the last silently: ``fx: 1000 ... fx: 5`` would be a
        focal length of 5 px). A ``<<`` merge may still be overridden, as YAML intends."""
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
                    continue
                key = self.construct_object(key_node)
                line = key_node.start_mark.line + 1
                try:
                    if key in seen:
                        raise _DuplicateKey(key, line, seen[key])
                    seen[key] = line
                except TypeError:  # an unhashable key: PyYAML's own error follows
                    continue
        return super().construct_mapping(node, deep=deep)


def _load(path: str | Path, what: str) -> Any:
    p = Path(path)
    a_what = ("an " if what[:1] in "aeiou" else "a ") + what  # "an extrinsics file"
    try:
        text = read_text(p, MAX_BYTES, what=what)
    except InputError as exc:
        raise CameraFileError(str(exc), kind=exc.kind) from None
    nesting = yaml_nesting(text)
    if nesting > MAX_YAML_NESTING:
        raise CameraFileError(
            f"{p}: nested {nesting} levels deep (more than {MAX_YAML_NESTING}); {a_what} holds plain numbers",
            kind="too_complex",
        )
    try:  # all documents: `rostopic echo` ends a message with a document marker '---'
        docs = [d for d in yaml.load_all(text, Loader=BoundedSafeLoader) if d is not None]
    except _TooComplex as exc:
        raise CameraFileError(
            f"{p}: refused: {exc}; {a_what} holds plain numbers", kind="too_complex"
        ) from None
    except _DuplicateKey as exc:
        raise CameraFileError(
            f"{p}:{exc.line}: key {excerpt(exc.key)} given twice (first on line {exc.first}); "
            f"{a_what} gives each key once",
            kind="duplicate_key",
        ) from None
    except RecursionError:
        raise CameraFileError(f"{p}: nested too deeply to read as {a_what}", kind="too_complex") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f":{mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise CameraFileError(
            f"{p}{where}: not valid YAML / JSON ({problem[:200]})", kind="not_yaml"
        ) from None
    if len(docs) > 1:
        raise CameraFileError(f"{p}: {len(docs)} YAML documents; {a_what} holds one")
    return docs[0] if docs else None


def _number(src: str, field: str, v: Any) -> float:
    """A finite number: a YAML / JSON number, or text that reads as a decimal number."""
    if isinstance(v, str) and _DECIMAL.fullmatch(v.strip()):
        x = float(v)
    elif isinstance(v, (int, float)) and not isinstance(v, bool):
        x = float(v) if not isinstance(v, int) or abs(v) < 2**1023 else math.inf
    else:
        x = math.nan
    if not math.isfinite(x):
        raise CameraFileError(f"{src}: {field} must be a finite number, got {excerpt(v)}")
    return x


def _numbers(src: str, field: str, v: Any, counts: tuple[int, ...]) -> list[float]:
    if isinstance(v, dict) and "data" in v:  # camera_calibration's {rows, cols, data}
        field, v = f"{field}.data", v["data"]
    if not isinstance(v, list) or len(v) not in counts:
        want = " or ".join(str(c) for c in counts)
        got = f"{len(v)} values" if isinstance(v, list) else excerpt(v)
        raise CameraFileError(f"{src}: {field} must be a list of {want} numbers, got {got}")
    return [_number(src, f"{field}[{i}]", x) for i, x in enumerate(v)]


def _size(src: str, field: str, v: Any) -> int:
    if isinstance(v, str) and v.strip().isdigit() and v.strip().isascii():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise CameraFileError(f"{src}: {field} must be a whole number of pixels > 0, got {excerpt(v)}")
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
            f"{src}: distortion_model {excerpt(model)} is not supported (plumb_bob or rational_polynomial)"
        )
    if len(coeffs) != _DIST_COUNTS[model]:
        raise CameraFileError(
            f"{src}: {d[0]}: {model} takes {_DIST_COUNTS[model]} coefficients, got {len(coeffs)}"
        )
    return tuple(coeffs)


def _intrinsic(src: str, field: str, m: list[float]) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of a row-major K (9 numbers) or P (12), after checking it is an intrinsic
    matrix (module docstring: bottom row, no skew, positive focal lengths)."""
    cols = len(m) // 3
    row = [m[i * cols : (i + 1) * cols] for i in range(3)]
    want_bottom = [0.0, 0.0, 1.0] + [0.0] * (cols - 3)
    if any(abs(a - b) > 1e-9 for a, b in zip(row[2], want_bottom)):
        got = ", ".join(f"{x:g}" for x in row[2])
        hint = ""
        if cols == 3 and row[0][2] == 0 and row[1][2] == 0 and (row[2][0] or row[2][1]):
            hint = (
                f"; it looks transposed (cx, cy in the bottom row): {field} is row-major, "
                "[fx, 0, cx, 0, fy, cy, 0, 0, 1]"
            )
        raise CameraFileError(
            f"{src}: {field}: the bottom row must be {' '.join(f'{x:g}' for x in want_bottom)}, got {got}{hint}"
        )
    fx, skew, cx = row[0][:3]
    lower, fy, cy = row[1][:3]
    if fx <= 0 or fy <= 0:
        raise CameraFileError(f"{src}: {field}: fx and fy must be > 0, got fx={fx:g}, fy={fy:g}")
    if lower != 0:
        raise CameraFileError(f"{src}: {field}: the element below fx must be 0, got {lower:g}")
    if abs(skew) > SKEW_TOLERANCE * fx:
        raise CameraFileError(
            f"{src}: {field}: skew {skew:g} (row 1, column 2) is not supported: OpenCV's camera model, "
            "which undistorts and projects here, has none (calibrate with zero skew)"
        )
    return fx, fy, cx, cy


def _no_binning_or_roi(src: str, doc: dict[str, Any]) -> None:
    """Refuse a CameraInfo whose image is binned or a region of interest: K then describes the
    full-resolution sensor, not the image the depth comes in (the message's ``binning_x``,
    ``binning_y`` > 1, ``roi`` with a non-zero size)."""
    for key in ("binning_x", "binning_y"):
        v = doc.get(key)
        if v is not None and _number(src, key, v) not in (0.0, 1.0):
            raise CameraFileError(
                f"{src}: {key} = {excerpt(v)}: a binned image is not supported (K is the full-resolution "
                "sensor's); give the camera_info of the image the depth is in"
            )
    roi = doc.get("roi")
    if isinstance(roi, dict) and any(
        roi.get(k) not in (None, 0) for k in ("x_offset", "y_offset", "width", "height")
    ):
        raise CameraFileError(
            f"{src}: roi {excerpt(roi)}: a region of interest is not supported (K is the full image's); "
            "give the camera_info of the image the depth is in"
        )


def _ros_camera(src: str, doc: dict[str, Any]) -> Camera:
    w = _first(doc, "image_width", "width")
    h = _first(doc, "image_height", "height")
    if w is None or h is None:
        raise CameraFileError(f"{src}: a camera_info needs width and height (image_width, image_height)")
    width, height = _size(src, w[0], w[1]), _size(src, h[0], h[1])
    _no_binning_or_roi(src, doc)
    k = _first(doc, "camera_matrix", "K", "k")
    kv = _numbers(src, k[0], k[1], (9,)) if k is not None else None
    if kv is not None and any(kv):
        field = f"{k[0]}.data" if isinstance(k[1], dict) else k[0]
        fx, fy, cx, cy = _intrinsic(src, field, kv)
        dist = _ros_distortion(src, doc)
    else:
        p = _first(doc, "projection_matrix", "P", "p")
        if p is None:
            raise CameraFileError(f"{src}: neither K (camera_matrix) nor P (projection_matrix) is given")
        pv = _numbers(src, p[0], p[1], (12,))
        field = f"{p[0]}.data" if isinstance(p[1], dict) else p[0]
        fx, fy, cx, cy = _intrinsic(src, field, pv)
        dist = None
    d = _first(doc, "distortion_coefficients", "D", "d")
    dist_field = (
        "distortion_coefficients" if d is None else (f"{d[0]}.data" if isinstance(d[1], dict) else d[0])
    )
    return _checked(Camera(fx, fy, cx, cy, width, height, dist, src), field, dist_field)


def _checked(cam: Camera, field: str, dist_field: str) -> Camera:
    """``cam`` after :meth:`Camera.check_over_image` (when its size is known), as CameraFileError
    naming ``field`` (the principal point's) or ``dist_field`` (the distortion's): the principal
    point is checked first, on the camera without distortion."""
    for f, c in ((field, replace(cam, dist=None)), (dist_field, cam)):
        try:
            c.check_over_image()
        except ValueError as exc:
            msg = str(exc).removeprefix(f"{cam.source}: ")
            raise CameraFileError(f"{cam.source}: {f}: {msg}") from None
    return cam


def camera_from_dict(doc: Any, source: str = "<camera>") -> Camera:
    """A :class:`Camera` from a loaded camera document (module docstring: either form).

    Raises:
        CameraFileError: naming ``source``, the field and the value.
    """
    if not isinstance(doc, dict):
        raise CameraFileError(f"{source}: expected a mapping of camera fields, got {excerpt(doc)}")
    if "fx" not in doc:
        if _first(doc, "camera_matrix", "K", "k", "projection_matrix", "P", "p") is None:
            raise CameraFileError(
                f"{source}: not a camera file: no fx / fy / cx / cy, no K and no P "
                f"(keys: {excerpt(sorted(excerpt(k, 40) for k in list(doc)[:50])[:10], 200)})"
            )
        return _ros_camera(source, doc)
    extra = [k for k in doc if k not in _SIMPLE_KEYS]
    if extra:
        raise CameraFileError(
            f"{source}: unknown field {excerpt(extra[0])}; known: {', '.join(_SIMPLE_KEYS)}"
        )
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in doc]
    if missing:
        raise CameraFileError(f"{source}: {missing[0]} is missing (fx, fy, cx, cy are required)")
    vals = {k: _number(source, k, doc[k]) for k in ("fx", "fy", "cx", "cy")}
    for k in ("fx", "fy"):
        if vals[k] <= 0:
            raise CameraFileError(f"{source}: {k} must be > 0, got {excerpt(doc[k])}")
    dist = doc.get("dist")
    coeffs = None if dist is None else tuple(_numbers(source, "dist", dist, (4, 5, 8)))
    size = {k: None if doc.get(k) is None else _size(source, k, doc[k]) for k in ("width", "height")}
    cam = Camera(
        vals["fx"], vals["fy"], vals["cx"], vals["cy"], size["width"], size["height"], coeffs, source
    )
    return _checked(cam, "cx / cy", "dist")


def read_camera(path: str | Path) -> Camera:
    """The intrinsics in a camera file (module docstring: ROS ``camera_info`` YAML, or the simple
    ``{fx, fy, cx, cy[, dist]}`` as JSON or YAML).

    Raises:
        CameraFileError: unreadable, over 1 MB, not YAML / JSON, aliases expanding past
            :data:`MAX_YAML_NODES`, or a field that cannot be used (module docstring).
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
        norm2 = sum(c * c for c in q)
        if abs(norm2 - 1.0) > QUATERNION_TOLERANCE:
            raise CameraFileError(
                f"{source}: rotation {excerpt(q)} is not a unit quaternion (|q| = {math.sqrt(norm2):.4g}; "
                f"|q|^2 must be 1 within {QUATERNION_TOLERANCE:g}, as tf2 requires)"
            )
        m = np.eye(4)
        m[:3, :3] = quaternion_to_matrix(q)
        m[:3, 3] = t
        return _near_base(source, "translation", m)
    elif isinstance(doc, list):
        m = doc
    else:
        raise CameraFileError(
            f"{source}: expected a 4x4 matrix, T_base_camera, or translation + rotation; got {excerpt(doc)}"
        )
    if isinstance(m, list) and len(m) == 4 and all(isinstance(r, list) for r in m):
        rows = [_numbers(source, f"{field}[{i}]", r, (4,)) for i, r in enumerate(m)]
    else:
        rows = np.reshape(_numbers(source, field, m, (16,)), (4, 4)).tolist()
    try:
        t = check_transform(rows, f"{source}: {field}")
    except ValueError as exc:
        raise CameraFileError(str(exc)) from None
    return _near_base(source, field, t)


def _near_base(source: str, field: str, t: np.ndarray) -> np.ndarray:
    """``t`` unless its translation puts the camera more than :data:`MAX_CAMERA_DISTANCE_M` from the
    robot base (a translation in millimetres read as metres)."""
    dist = float(np.linalg.norm(t[:3, 3]))
    if dist > MAX_CAMERA_DISTANCE_M:
        raise CameraFileError(
            f"{source}: {field}: the camera is {dist:.4g} m from the robot base (translation "
            f"{excerpt([round(float(x), 6) for x in t[:3, 3]])}); more than {MAX_CAMERA_DISTANCE_M:g} m is "
            "not a table-top setup: is the translation in millimetres? (it must be metres)"
        )
    return t


def read_extrinsics(path: str | Path) -> np.ndarray:
    """``T_base_camera`` from an extrinsics file (YAML or JSON; module docstring).

    Raises:
        CameraFileError: unreadable, not YAML / JSON, or not a rigid 4x4 transform.
    """
    return extrinsics_from_doc(_load(path, "extrinsics file"), str(path))
