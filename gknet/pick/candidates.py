"""The ``--candidates`` file of ``gknet pick``: grasps from any detector, as JSON
(``schemas/candidates.schema.json``): a list ``[[cx, cy, w, h, theta], ...]`` (pixels, radians, best
first) or an object with ``"grasps"`` and optional ``"scores"``; ``gknet predict --json`` output is
accepted as it is. Read under a 64 MB cap; a file nested deeper than JSON's parser recurses is refused."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from gkdata.inputs import TEXT_CAPS, InputError, read_capped

__all__ = ["CandidatesError", "read_candidates"]


class CandidatesError(ValueError):
    """A ``--candidates`` file that cannot be used; the message names the file and the value."""


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_candidates(
    path: str | Path, image_size: tuple[int, int] | None = None
) -> tuple[list[list[float]], list[float] | None]:
    """Grasps (and scores, when given) from a ``--candidates`` file (schemas/candidates.schema.json).

    Accepted: a JSON list of ``[cx, cy, w, h, theta]`` (pixels, radians, CONVENTIONS.md); or an
    object with ``"grasps"`` (that list) and optional ``"scores"`` (one number per grasp, higher is
    better); other keys are ignored, so ``gknet predict --json`` output is accepted as it is. Its
    ``"image_size"`` ([width, height]), when present, must be the depth image's.

    Raises:
        CandidatesError: naming the file and the offending entry.
    """
    p = Path(path)
    try:
        doc = json.loads(read_capped(p, TEXT_CAPS["json"], what="candidates file").decode("utf-8"))
    except OSError as exc:
        raise CandidatesError(f"{p}: cannot read the candidates file ({exc.strerror or exc})") from None
    except InputError as exc:  # over the cap, a device, a folder, a socket
        raise CandidatesError(str(exc)) from None
    except UnicodeDecodeError as exc:
        raise CandidatesError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise CandidatesError(f"{p}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise CandidatesError(
            f"{p}: JSON nested too deeply (a candidates file is a list of 5-number lists)"
        ) from None
    scores = None
    if isinstance(doc, dict):
        if "grasps" not in doc:
            raise CandidatesError(f"{p}: an object needs a 'grasps' list; keys are {sorted(doc)[:10]}")
        ver = doc.get("format_version")
        if isinstance(ver, str) and ver.split(".")[0].isdigit() and int(ver.split(".")[0]) > 1:
            raise CandidatesError(f"{p}: format_version {ver!r} is newer than this gknet reads (1.x)")
        size = doc.get("image_size")
        if image_size is not None and size is not None and list(size) != list(image_size):
            raise CandidatesError(
                f"{p}: image_size {size} differs from the depth image's {list(image_size)} (width, height)"
            )
        grasps, scores = doc["grasps"], doc.get("scores")
    elif isinstance(doc, list):
        grasps = doc
    else:
        raise CandidatesError(
            f"{p}: expected a list of grasps or an object with 'grasps', got {type(doc).__name__}"
        )
    if not isinstance(grasps, list):
        raise CandidatesError(f"{p}: 'grasps' must be a list, got {str(grasps)[:60]!r}")
    for i, g in enumerate(grasps):
        if not (isinstance(g, list) and len(g) == 5 and all(_is_number(x) for x in g)):
            raise CandidatesError(
                f"{p}: grasps[{i}]: expected 5 finite numbers [cx, cy, w, h, theta], got {json.dumps(g)[:80]}"
            )
        if g[2] <= 0 or g[3] < 0:
            raise CandidatesError(f"{p}: grasps[{i}]: need w > 0 and h >= 0, got w={g[2]}, h={g[3]}")
    if scores is not None:
        if not isinstance(scores, list) or len(scores) != len(grasps):
            n = len(scores) if isinstance(scores, list) else type(scores).__name__
            raise CandidatesError(
                f"{p}: 'scores' must be a list of one number per grasp ({len(grasps)}), got {n}"
            )
        for i, s in enumerate(scores):
            if not _is_number(s):
                raise CandidatesError(f"{p}: scores[{i}]: expected a finite number, got {json.dumps(s)[:40]}")
    return [[float(x) for x in g] for g in grasps], None if scores is None else [float(s) for s in scores]
