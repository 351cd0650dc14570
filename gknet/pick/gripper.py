"""The ``--gripper`` file of ``gknet pick``: YAML read with PyYAML, then checked key by key.

A gripper file is a YAML mapping of the keys in :data:`GRIPPER_KEYS` to plain positive numbers::

    # a Robotiq 2F-85 seen by a 580 px camera
    fx: 580
    finger_width_m: 0.012     # along the opening axis
    max_opening_m: 0.085

The file is read by :func:`gkdata.inputs.read_text` (1 MB cap, ``TEXT_CAPS["yaml"]``; regular files
and pipes only; a UTF-8 BOM removed), the one reader of camera files too. Any YAML that
``yaml.safe_load`` reads is read (document markers, flow style, comments, CRLF); what a gripper cannot mean is refused with ``FILE:LINE``, the value and why (the
lines come from the YAML nodes): not a mapping, an unknown key, a key given twice (which
``safe_load`` itself would take silently, the last winning), a value that is not a plain decimal
number (quoted, a list, ``.inf``, ``yes``), a number that is not finite and positive, lengths
in two units, and a length in metres over :data:`MAX_METRES` (millimetres written as metres). Values in messages are bounded excerpts (:func:`gkdata.inputs.excerpt`); the YAML is
only composed (nodes, never expanded), so aliases cost nothing, and a file nesting ``[`` / ``{``
deeper than :data:`gkdata.camera.files.MAX_YAML_NESTING` is refused before it is parsed.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import yaml

from gkdata.camera.files import MAX_YAML_NESTING, yaml_nesting
from gkdata.inputs import TEXT_CAPS, InputError, excerpt, read_text

if TYPE_CHECKING:
    from gknet.pick.scoring import GripperModel

__all__ = ["GRIPPER_KEYS", "METRE_DEFAULTS", "GripperFileError", "parse_gripper_text", "read_gripper"]

#: ``--gripper`` keys: (meaning, default). Lengths take the suffix of their unit; ``fx`` goes with ``_m``.
GRIPPER_KEYS: dict[str, tuple[str, str]] = {
    "finger_width_px": ("finger extent along the opening axis, pixels", "10"),
    "finger_depth_px": ("finger (jaw) extent along the jaw axis, pixels", "each grasp's h"),
    "max_opening_px": ("largest opening w, pixels", "200"),
    "finger_width_m": ("finger extent along the opening axis, metres", "0.01"),
    "finger_depth_m": ("finger (jaw) extent along the jaw axis, metres", "each grasp's h"),
    "max_opening_m": ("largest opening w, metres", "0.085"),
    "fx": (
        "focal length in pixels: metres -> pixels at each grasp's depth (needed with the _m keys)",
        "none",
    ),
}
#: the metre keys' defaults
METRE_DEFAULTS = {"finger_width": 0.01, "max_opening": 0.085}
#: the largest length in metres a gripper key may give (a Robotiq 2F-140 opens 0.14 m): past it the
#: value is taken to be in millimetres and refused
MAX_METRES = 1.0
#: the cap on a gripper file's size (bytes)
MAX_BYTES = TEXT_CAPS["yaml"]
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


class GripperFileError(ValueError):
    """A ``--gripper`` file that cannot describe a gripper; the message names file:line and value.
    ``kind``: the :class:`gkdata.inputs.InputError` kind for a file that cannot be read
    (``"too_large"``, ``"not_a_file"``, ``"not_text"``, ``"unreadable"``), ``"not_yaml"``, or
    ``"field"``."""

    kind = "field"

    def __init__(self, message: str, *, kind: str | None = None) -> None:
        super().__init__(message)
        if kind is not None:
            self.kind = kind


def _raw(text: str, node: yaml.Node) -> str:
    """The node's text as written in the file (for messages)."""
    return text[node.start_mark.index : node.end_mark.index].strip()


def _line(text: str, line: int) -> str:
    """Line ``line`` (0-based) of ``text``, stripped, found without splitting the whole text."""
    start = 0
    for _ in range(line):
        start = text.find("\n", start) + 1
        if start == 0:
            return ""
    end = text.find("\n", start)
    return text[start : end if end >= 0 else len(text)].strip()


def parse_gripper_text(text: str, source: str = "<gripper>") -> dict[str, tuple[float, int]]:
    """A gripper file's text -> ``{key: (value, line)}`` (lines 1-based).

    Raises:
        GripperFileError: naming ``source:line``, the value and why (module docstring).
    """
    nesting = yaml_nesting(text)
    if nesting > MAX_YAML_NESTING:
        raise GripperFileError(
            f"{source}: nested {nesting} levels deep (more than {MAX_YAML_NESTING}); a gripper file is "
            "'key: number' lines",
            kind="not_yaml",
        )
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
    except RecursionError:
        raise GripperFileError(f"{source}: nested too deeply to be a gripper file", kind="not_yaml") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        line = mark.line + 1 if mark is not None else 1
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise GripperFileError(
            f"{source}:{line}: not valid YAML ({problem[:200]})", kind="not_yaml"
        ) from None
    if root is None:
        return {}
    if not isinstance(root, yaml.MappingNode):
        line = root.start_mark.line
        raise GripperFileError(
            f"{source}:{line + 1}: expected 'key: number', got {excerpt(_line(text, line))}"
        )
    out: dict[str, tuple[float, int]] = {}
    for key_node, value_node in root.value:
        no = key_node.start_mark.line + 1
        where = f"{source}:{no}"
        key = key_node.value if isinstance(key_node, yaml.ScalarNode) else _raw(text, key_node)
        if key not in GRIPPER_KEYS:
            raise GripperFileError(
                f"{where}: unknown key {excerpt(key)}; known keys: {', '.join(GRIPPER_KEYS)}"
            )
        if key in out:
            raise GripperFileError(
                f"{where}: {key} given twice (first on line {out[key][1]}), value {excerpt(_raw(text, value_node))}"
            )
        if (
            isinstance(value_node, yaml.ScalarNode)
            and value_node.tag.endswith(":null")
            and not value_node.style
        ):
            raise GripperFileError(f"{where}: {key} has no value")
        raw = _raw(text, value_node)
        if not (
            isinstance(value_node, yaml.ScalarNode)
            and not value_node.style
            and _NUMBER.fullmatch(value_node.value)
        ):
            raise GripperFileError(f"{where}: {key} must be a plain number, got {excerpt(raw)}")
        v = float(value_node.value)
        if not math.isfinite(v) or v <= 0:
            raise GripperFileError(f"{where}: {key} must be a finite number > 0, got {excerpt(raw)}")
        out[key] = (v, no)
    return out


def read_gripper(path: str | Path, *, camera_fx: float | None = None) -> GripperModel:
    """A :class:`gknet.pick.scoring.GripperModel` from a ``--gripper`` file (keys :data:`GRIPPER_KEYS`).

    Either all given lengths end in ``_px`` (pixels; ``fx`` not allowed) or all in ``_m``
    (metres; ``fx`` required, unless ``camera_fx`` is given: the focal length of the camera file
    of ``--camera``, used when the file has no ``fx``); lengths not given take the defaults of
    their unit.

    Raises:
        GripperFileError: unreadable file (or over 1 MB), not a gripper (:func:`parse_gripper_text`),
            or keys that do not fit together.
    """
    from gknet.pick.scoring import GripperModel

    p = Path(path)
    try:
        text = read_text(p, MAX_BYTES, what="gripper file")
    except InputError as exc:
        raise GripperFileError(str(exc), kind=exc.kind) from None
    kv = parse_gripper_text(text, str(p))
    px = sorted((line, k) for k, (_, line) in kv.items() if k.endswith("_px"))
    m = sorted((line, k) for k, (_, line) in kv.items() if k.endswith("_m"))
    if px and m:
        line, key = max(px[0], m[0])
        raise GripperFileError(
            f"{p}:{line}: {key} mixes units with {min(px[0], m[0])[1]} (line {min(px[0], m[0])[0]}); "
            "give all lengths in _px or all in _m"
        )
    for key in (k for _, k in m):
        if kv[key][0] > MAX_METRES:
            raise GripperFileError(
                f"{p}:{kv[key][1]}: {key} = {kv[key][0]:g} m: more than {MAX_METRES:g} m is no gripper "
                "(millimetres? the _m keys are metres)"
            )
    if px and "fx" in kv:
        raise GripperFileError(
            f"{p}:{kv['fx'][1]}: fx = {kv['fx'][0]:g} is only used with lengths in metres (_m keys)"
        )
    if m and "fx" not in kv:
        if camera_fx is None:
            raise GripperFileError(
                f"{p}:{m[0][0]}: {m[0][1]} is in metres; fx (focal length, pixels) or a camera file (--camera) "
                "is needed to convert it"
            )
        kv["fx"] = (float(camera_fx), 0)
    if m or "fx" in kv:  # metres (fx alone: the metre defaults)
        return GripperModel(
            finger_width=kv.get("finger_width_m", (METRE_DEFAULTS["finger_width"], 0))[0],
            finger_depth=kv["finger_depth_m"][0] if "finger_depth_m" in kv else None,
            max_opening=kv.get("max_opening_m", (METRE_DEFAULTS["max_opening"], 0))[0],
            fx=kv["fx"][0],
        )
    d = GripperModel()
    return GripperModel(
        finger_width=kv.get("finger_width_px", (d.finger_width, 0))[0],
        finger_depth=kv["finger_depth_px"][0] if "finger_depth_px" in kv else None,
        max_opening=kv.get("max_opening_px", (d.max_opening, 0))[0],
    )
