"""``gknet pick``: choose the grasp to execute in clutter (GKNet candidates + the bin-picking score).

The command is a click command object, registered on the ``gknet`` group by ``cli.add_command``
for each of :data:`COMMANDS`. Until then it runs on its own::

    python -m cli.pick_cli --candidates c.json --depth d.npy --json

Exit codes as ``gknet``: 0 success (also when no candidate is valid: ``chosen`` is then null);
2 usage error (options, the --gripper file); 3 an input could not be used (checkpoint, image,
depth, candidates file, no valid depth for the support plane).

Files: the ``--json`` output is ``schemas/pick.schema.json``; ``--candidates`` files are
``schemas/candidates.schema.json``; ``--gripper`` files are the flat YAML subset parsed by
:func:`read_gripper` (keys in :data:`GRIPPER_KEYS`).
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any, NoReturn

import click

from cli.common import dumps as _dumps
from cli.common import guard_folder, guard_outputs

EXIT_OK, EXIT_USAGE, EXIT_IO = 0, 2, 3
PICK_FORMAT = "gknet-pick"
PICK_FORMAT_VERSION = "1.1"  # 1.1: the plane support says its model

__all__ = ["pick", "COMMANDS", "GripperFileError", "CandidatesError", "GRIPPER_KEYS", "read_gripper", "parse_gripper_text",
           "read_candidates", "main"]

#: ``--gripper`` keys: (meaning, default). Lengths take the suffix of their unit; ``fx`` goes with ``_m``.
GRIPPER_KEYS: dict[str, tuple[str, str]] = {
    "finger_width_px": ("finger extent along the opening axis, pixels", "10"),
    "finger_depth_px": ("finger (jaw) extent along the jaw axis, pixels", "each grasp's h"),
    "max_opening_px": ("largest opening w, pixels", "200"),
    "finger_width_m": ("finger extent along the opening axis, metres", "0.01"),
    "finger_depth_m": ("finger (jaw) extent along the jaw axis, metres", "each grasp's h"),
    "max_opening_m": ("largest opening w, metres", "0.085"),
    "fx": ("focal length in pixels: metres -> pixels at each grasp's depth (needed with the _m keys)", "none"),
}
_METRE_DEFAULTS = {"finger_width": 0.01, "max_opening": 0.085}
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_LINE = re.compile(r"([A-Za-z_][A-Za-z0-9_]*):(?:[ \t]+(.*?))?[ \t]*")


class GripperFileError(ValueError):
    """A ``--gripper`` file that is not the accepted flat YAML subset; the message names file:line and value."""


class CandidatesError(ValueError):
    """A ``--candidates`` file that cannot be used; the message names the file and the value."""


def _fail(message: str, code: int) -> NoReturn:
    click.echo(f"gknet: error: {message}", err=True)
    sys.exit(code)


# --------------------------------------------------------------------------------------------
# --gripper: a flat YAML subset
# --------------------------------------------------------------------------------------------


def parse_gripper_text(text: str, source: str = "<gripper>") -> dict[str, tuple[float, int]]:
    """``key: number`` lines -> ``{key: (value, line)}``.

    Accepted: blank lines, ``#`` comments (whole line, or after the value following a blank),
    CRLF or LF line ends, a UTF-8 BOM. Everything else is refused with ``source:line``, the value
    and why: indented (nested) lines, lists, quoted or other non-numeric values, YAML document
    markers, a key without a value, duplicate keys, unknown keys, non-finite or non-positive numbers.
    """
    out: dict[str, tuple[float, int]] = {}
    for no, raw in enumerate(text.lstrip("\ufeff").split("\n"), start=1):
        line = raw[:-1] if raw.endswith("\r") else raw
        body = line.strip()
        if not body or body.startswith("#"):
            continue
        body = re.sub(r"[ \t]+#.*$", "", line).rstrip()
        where = f"{source}:{no}"
        if line[:1] in (" ", "\t"):
            raise GripperFileError(f"{where}: indented line {line.strip()!r}: only flat 'key: number' lines are accepted")
        m = _LINE.fullmatch(body)
        if m is None:
            raise GripperFileError(f"{where}: expected 'key: number', got {body!r}")
        key, value = m.group(1), m.group(2)
        if key not in GRIPPER_KEYS:
            raise GripperFileError(f"{where}: unknown key {key!r}; known keys: {', '.join(GRIPPER_KEYS)}")
        if not value:
            raise GripperFileError(f"{where}: {key} has no value")
        if not _NUMBER.fullmatch(value):
            raise GripperFileError(f"{where}: {key} must be a plain number, got {value!r}")
        v = float(value)
        if not math.isfinite(v) or v <= 0:
            raise GripperFileError(f"{where}: {key} must be a finite number > 0, got {value!r}")
        if key in out:
            raise GripperFileError(f"{where}: {key} given twice (first on line {out[key][1]}), value {value!r}")
        out[key] = (v, no)
    return out


def read_gripper(path: str | Path) -> "GripperModel":  # noqa: F821
    """A :class:`gknet.scoring.GripperModel` from a ``--gripper`` file (keys :data:`GRIPPER_KEYS`).

    Either all given lengths end in ``_px`` (pixels; ``fx`` not allowed) or all in ``_m``
    (metres; ``fx`` required); lengths not given take the defaults of their unit.

    Raises:
        GripperFileError: unreadable file, a line outside the subset, or keys that do not fit together.
    """
    from gknet.scoring import GripperModel

    from gkdata.outputs import TEXT_CAPS, InputTooLargeError, read_capped

    p = Path(path)
    try:
        text = read_capped(p, TEXT_CAPS["yaml"], what="gripper file").decode("utf-8")
    except InputTooLargeError as exc:
        raise GripperFileError(str(exc)) from None
    except OSError as exc:
        raise GripperFileError(f"{p}: cannot read the gripper file ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise GripperFileError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    kv = parse_gripper_text(text, str(p))
    px = sorted((line, k) for k, (_, line) in kv.items() if k.endswith("_px"))
    m = sorted((line, k) for k, (_, line) in kv.items() if k.endswith("_m"))
    if px and m:
        line, key = max(px[0], m[0])
        raise GripperFileError(f"{p}:{line}: {key} mixes units with {min(px[0], m[0])[1]} (line {min(px[0], m[0])[0]}); "
                               "give all lengths in _px or all in _m")
    if px and "fx" in kv:
        raise GripperFileError(f"{p}:{kv['fx'][1]}: fx = {kv['fx'][0]:g} is only used with lengths in metres (_m keys)")
    if m and "fx" not in kv:
        raise GripperFileError(f"{p}:{m[0][0]}: {m[0][1]} is in metres; fx (focal length, pixels) is needed to convert it")
    if m or "fx" in kv:  # metres (fx alone: the metre defaults)
        return GripperModel(finger_width=kv.get("finger_width_m", (_METRE_DEFAULTS["finger_width"], 0))[0],
                            finger_depth=kv["finger_depth_m"][0] if "finger_depth_m" in kv else None,
                            max_opening=kv.get("max_opening_m", (_METRE_DEFAULTS["max_opening"], 0))[0], fx=kv["fx"][0])
    d = GripperModel()
    return GripperModel(finger_width=kv.get("finger_width_px", (d.finger_width, 0))[0],
                        finger_depth=kv["finger_depth_px"][0] if "finger_depth_px" in kv else None,
                        max_opening=kv.get("max_opening_px", (d.max_opening, 0))[0])


# --------------------------------------------------------------------------------------------
# --candidates
# --------------------------------------------------------------------------------------------


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_candidates(path: str | Path, image_size: tuple[int, int] | None = None) -> tuple[list[list[float]], list[float] | None]:
    """Grasps (and scores, when given) from a ``--candidates`` file (schemas/candidates.schema.json).

    Accepted: a JSON list of ``[cx, cy, w, h, theta]`` (pixels, radians, CONVENTIONS.md); or an
    object with ``"grasps"`` (that list) and optional ``"scores"`` (one number per grasp, higher is
    better); other keys are ignored, so ``gknet predict --json`` output is accepted as it is. Its
    ``"image_size"`` ([width, height]), when present, must be the depth image's.

    Raises:
        CandidatesError: naming the file and the offending entry.
    """
    from gkdata.outputs import TEXT_CAPS, InputTooLargeError, read_capped

    p = Path(path)
    try:
        doc = json.loads(read_capped(p, TEXT_CAPS["json"], what="candidates file").decode("utf-8"))
    except OSError as exc:
        raise CandidatesError(f"{p}: cannot read the candidates file ({exc.strerror or exc})") from None
    except InputTooLargeError as exc:
        raise CandidatesError(str(exc)) from None
    except UnicodeDecodeError as exc:
        raise CandidatesError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise CandidatesError(f"{p}: not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise CandidatesError(f"{p}: JSON nested too deeply (a candidates file is a list of 5-number lists)") from None
    scores = None
    if isinstance(doc, dict):
        if "grasps" not in doc:
            raise CandidatesError(f"{p}: an object needs a 'grasps' list; keys are {sorted(doc)[:10]}")
        ver = doc.get("format_version")
        if isinstance(ver, str) and ver.split(".")[0].isdigit() and int(ver.split(".")[0]) > 1:
            raise CandidatesError(f"{p}: format_version {ver!r} is newer than this gknet reads (1.x)")
        size = doc.get("image_size")
        if image_size is not None and size is not None and list(size) != list(image_size):
            raise CandidatesError(f"{p}: image_size {size} differs from the depth image's {list(image_size)} (width, height)")
        grasps, scores = doc["grasps"], doc.get("scores")
    elif isinstance(doc, list):
        grasps = doc
    else:
        raise CandidatesError(f"{p}: expected a list of grasps or an object with 'grasps', got {type(doc).__name__}")
    if not isinstance(grasps, list):
        raise CandidatesError(f"{p}: 'grasps' must be a list, got {str(grasps)[:60]!r}")
    for i, g in enumerate(grasps):
        if not (isinstance(g, list) and len(g) == 5 and all(_is_number(x) for x in g)):
            raise CandidatesError(f"{p}: grasps[{i}]: expected 5 finite numbers [cx, cy, w, h, theta], got {json.dumps(g)[:80]}")
        if g[2] <= 0 or g[3] < 0:
            raise CandidatesError(f"{p}: grasps[{i}]: need w > 0 and h >= 0, got w={g[2]}, h={g[3]}")
    if scores is not None:
        if not isinstance(scores, list) or len(scores) != len(grasps):
            n = len(scores) if isinstance(scores, list) else type(scores).__name__
            raise CandidatesError(f"{p}: 'scores' must be a list of one number per grasp ({len(grasps)}), got {n}")
        for i, s in enumerate(scores):
            if not _is_number(s):
                raise CandidatesError(f"{p}: scores[{i}]: expected a finite number, got {json.dumps(s)[:40]}")
    return [[float(x) for x in g] for g in grasps], None if scores is None else [float(s) for s in scores]


# --------------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------------


def _depth_shape(path: str) -> tuple[int, int]:
    """(H, W) of a depth file, to read it with gknet.predict.read_depth when there is no --rgb."""
    import cv2
    import numpy as np

    if path.endswith(".npy"):
        try:
            return tuple(np.load(path, mmap_mode="r").shape[:2])  # type: ignore[return-value]
        except Exception as exc:  # noqa: BLE001 - any numpy failure is an unusable file
            raise ValueError(f"{path}: not a readable .npy depth ({exc})") from None
    raw = cv2.imread(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: not a readable depth image")
    return tuple(raw.shape[:2])  # type: ignore[return-value]


def _torch_device(name: str) -> Any:
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name not in ("cpu", "cuda") and not name.startswith("cuda:"):
        _fail(f"--device must be auto, cpu or cuda (value {name!r})", EXIT_USAGE)
    if name.startswith("cuda") and not torch.cuda.is_available():
        _fail("--device cuda asked for, but torch sees no CUDA device", EXIT_USAGE)
    return torch.device(name)


def _num(x: Any) -> float | None:
    v = float(x)
    return v if math.isfinite(v) else None


def _weights(text: str) -> "ScoreWeights":  # noqa: F821
    from gknet.scoring import ScoreWeights

    parts = [s.strip() for s in text.split(",")]
    try:
        vals = [float(s) for s in parts]
        if len(vals) != 3:
            raise ValueError
        return ScoreWeights(*vals)
    except ValueError:
        _fail(f"--weights must be three numbers >= 0, collision,occupancy,height (value {text!r})", EXIT_USAGE)


_HELP = f"""Choose the grasp to execute in clutter: score candidate grasps on a top-down depth image with the
bin-picking score of the GKNet paper, rank them and show the chosen one.

\b
Scores, each in [0, 1] (gknet/scoring.py has the exact definitions):
  s_c collision: share of the two finger rectangles' pixels deeper than the grasp centre (free below the fingertips)
  s_o occupancy: share of the pixels between the fingers above the support surface
  s_h height:    |d(centre) - d_support(centre)| / d_support(centre), higher for objects standing higher
  s_g = s_c + s_o + s_h (weighted by --weights); the chosen grasp is the valid one with the largest s_g.
The fingers sit beyond the opening: from lm (rm) outward along the opening axis by the finger width,
across the jaw axis by the finger depth. Rejected candidates (reason shown): not_finite,
outside_image, no_depth_at_centre, no_support_at_centre, opening_exceeds_gripper.

\b
Candidates: --checkpoint runs GKNet on --rgb and --depth and scores its --top best grasps;
--candidates FILE.json takes grasps from any detector instead (schemas/candidates.schema.json):
  [[cx, cy, w, h, theta], ...]                      pixels, radians, best first
  {{"grasps": [[...], ...], "scores": [s, ...]}}     optional scores (higher better) order them
`gknet predict --json` output is accepted as it is (other keys are ignored).

\b
--gripper FILE.yaml: flat 'key: number' lines, '#' comments. Keys (default):
""" + "\n".join(f"  {k:<16} {m} ({d})" for k, (m, d) in GRIPPER_KEYS.items()) + """
Give all lengths in _px, or all in _m with fx. Without --gripper: 10 px fingers of the grasp's h,
200 px maximum opening.

\b
Exit codes: 0 success (chosen is null when no candidate is valid); 2 usage error (options, the
gripper file); 3 an input could not be used (checkpoint, image, depth, candidates file, no valid
depth for the support plane).
"""


@click.command("pick", help=_HELP, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 110})
@click.option("--checkpoint", default=None, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="GKNet checkpoint that proposes the candidates (needs --rgb). Either this or --candidates.")
@click.option("--candidates", "candidates_path", default=None, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="JSON file of candidate grasps from any detector, instead of --checkpoint (at most 64 MB).")
@click.option("--rgb", "rgb_path", default=None, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="Colour image (needed with --checkpoint; with --candidates only shown in the recording).")
@click.option("--depth", "depth_path", required=True, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="Top-down depth of the scene: float TIFF in metres, 16-bit PNG in mm, or .npy in metres; non-positive "
              "values are invalid. Required.")
@click.option("--table-depth", default=None, type=click.FloatRange(min=0, min_open=True),
              help="Depth of the support surface (table, bin floor) in metres. Default: a plane fitted robustly (RANSAC) "
              "to the depth image.")
@click.option("--support-model", default="inverse_depth", show_default=True, type=click.Choice(["inverse_depth", "depth"]),
              help="Form of the fitted support plane: inverse_depth (1/d affine in the pixel: exact for a table seen by a "
              "pinhole camera, tilted or not) or depth (d affine in the pixel: exact only for a table facing the camera; "
              "off by up to 2.3 mm under Jacquard's tilted camera).")
@click.option("--gripper", "gripper_path", default=None, type=click.Path(exists=True, dir_okay=False, path_type=str),
              help="Gripper model, flat YAML (keys above; at most 1 MB). Default: 10 px fingers, grasp's h, 200 px opening.")
@click.option("--weights", default="1,1,1", show_default=True, help="Weights of s_c, s_o, s_h in s_g.")
@click.option("--top", default=100, show_default=True, type=click.IntRange(1, 10000),
              help="Candidates scored: the network's best --top, or the file's first --top (by score when it has scores).")
@click.option("--device", default="auto", show_default=True, help="auto (CUDA when available), cpu or cuda (--checkpoint).")
@click.option("--show", "show_rows", default=20, show_default=True, type=click.IntRange(0, 10000),
              help="Rows of the ranked list printed (0 = all); --json always has all.")
@click.option("--save", default=None, type=click.Path(dir_okay=False, path_type=str),
              help="Also write a rerun recording (.rrd): rgb, depth, support, candidates, the chosen grasp with its finger "
              "rectangles and free / colliding pixels, and per-candidate score maps.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object (schemas/pick.schema.json).")
def pick(checkpoint: str | None, candidates_path: str | None, rgb_path: str | None, depth_path: str, table_depth: float | None,
         support_model: str, gripper_path: str | None, weights: str, top: int, device: str, show_rows: int, save: str | None,
         as_json: bool) -> None:
    import time

    import numpy as np

    t0 = time.perf_counter()
    if (checkpoint is None) == (candidates_path is None):
        _fail("give either --checkpoint CKPT or --candidates FILE.json", EXIT_USAGE)
    if checkpoint is not None and rgb_path is None:
        _fail("--checkpoint needs --rgb (the network's input)", EXIT_USAGE)
    w8 = _weights(weights)
    guard_outputs("gknet", [("--save", save)], [("the checkpoint", checkpoint), ("the rgb image", rgb_path),
                                                 ("the depth", depth_path), ("the candidates file", candidates_path),
                                                 ("the gripper file", gripper_path)])
    guard_folder("gknet", "--save", save)
    from gknet.scoring import GripperModel, fit_support_plane, score_grasps

    try:
        gripper = read_gripper(gripper_path) if gripper_path else GripperModel()
    except (GripperFileError, ValueError) as exc:
        _fail(str(exc), EXIT_USAGE)
    from gknet.predict import read_depth, read_image

    try:
        rgb = read_image(rgb_path) if rgb_path else None
        depth = read_depth(depth_path, rgb.shape[:2] if rgb is not None else _depth_shape(depth_path))
    except ValueError as exc:
        _fail(str(exc), EXIT_IO)
    h, w = depth.shape
    net_scores: list[float] | None
    if checkpoint is not None:
        from gknet.checkpoint import CheckpointError
        from gknet.predict import load_model, predict

        dev = _torch_device(device)
        try:
            model, ck = load_model(checkpoint, dev)
        except CheckpointError as exc:
            _fail(str(exc), EXIT_IO)
        res = predict(model, ck, rgb, depth, top=top, device=dev)
        grasps_l, net_scores = res["grasps"], res["scores"]
        file_index = list(range(len(grasps_l)))
    else:
        try:
            grasps_l, net_scores = read_candidates(candidates_path, (w, h))
        except CandidatesError as exc:
            _fail(str(exc), EXIT_IO)
        order = list(range(len(grasps_l)))
        if net_scores is not None:
            order.sort(key=lambda i: -net_scores[i])  # stable: ties in file order
        file_index = order[:top]
        grasps_l = [grasps_l[i] for i in file_index]
        net_scores = None if net_scores is None else [net_scores[i] for i in file_index]
    grasps = np.asarray(grasps_l, np.float32).reshape(-1, 5)
    if table_depth is not None:
        support: Any = float(table_depth)
        support_doc: dict[str, Any] = {"kind": "table", "depth": float(table_depth)}
    else:
        try:
            support = fit_support_plane(depth, model=support_model)
        except ValueError as exc:
            _fail(f"{depth_path}: {exc}", EXIT_IO)
        support_doc = {"kind": "plane", **support.as_dict()}
    sc = score_grasps(depth, grasps, gripper, support=support, weights=w8)
    rows = []
    for rank, i in enumerate(sc.ranking.tolist(), start=1):
        rows.append({"rank": rank, "index": int(file_index[i]), "grasp": [float(x) for x in grasps[i]],
                     "network_score": None if net_scores is None else float(net_scores[i]),
                     "s_c": _num(sc.collision[i]), "s_o": _num(sc.occupancy[i]), "s_h": _num(sc.height[i]),
                     "s_g": _num(sc.total[i]), "valid": bool(sc.valid[i]), "reason": sc.reason[i] or None,
                     "centre_depth": _num(sc.centre_depth[i]), "support_depth": _num(sc.support_depth[i])})
    best = sc.best
    chosen = None
    if best is not None:
        left, right, inner = sc.regions(best)
        chosen = {**rows[0], "fingers": {"left": left[0].tolist(), "right": right[0].tolist(), "interior": inner[0].tolist(),
                                         "finger_width_px": float(sc.finger_width_px[best]),
                                         "finger_depth_px": float(sc.finger_depth_px[best])}}
    doc: dict[str, Any] = {
        "format": PICK_FORMAT, "format_version": PICK_FORMAT_VERSION,
        "source": {"checkpoint": checkpoint, "candidates": candidates_path},
        "rgb": rgb_path, "depth": depth_path, "image_size": [int(w), int(h)], "gripper": gripper.as_dict(),
        "support": support_doc, "weights": {"collision": w8.collision, "occupancy": w8.occupancy, "height": w8.height},
        "candidates": rows, "valid": int(sc.valid.sum()),
        "rejected": {r: int(sum(1 for x in sc.reason if x == r)) for r in sorted(set(sc.reason) - {""})},
        "chosen": chosen,
    }
    if save:
        from gkdata.outputs import atomic_path

        try:
            with atomic_path(save) as tmp:
                _save_recording(str(tmp), rgb, depth, support, sc, net_scores)
        except (OSError, RuntimeError) as exc:  # rerun reports file errors as RuntimeError
            _fail(f"{save}: cannot write the recording ({getattr(exc, 'strerror', None) or exc})", EXIT_IO)
        doc["recording"] = save
    doc["seconds"] = round(time.perf_counter() - t0, 4)
    if as_json:
        click.echo(_dumps(doc, indent=2))
        return
    _print(doc, show_rows)
    if save:
        click.echo(f"wrote {save} (open it with: rerun {save})")


def _print(doc: dict[str, Any], show_rows: int) -> None:
    from rich.console import Console
    from rich.table import Table

    def f(x: float | None, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    rows = doc["candidates"] if show_rows == 0 else doc["candidates"][:show_rows]
    t = Table(title=f"{doc['depth']}: {len(doc['candidates'])} candidates, {doc['valid']} valid"
              + (f" (showing {len(rows)})" if len(rows) < len(doc["candidates"]) else ""))
    for c in ("rank", "#", "cx", "cy", "w", "theta (deg)", "network", "s_c", "s_o", "s_h", "s_g", "rejected"):
        t.add_column(c, justify="left" if c == "rejected" else "right")
    for r in rows:
        g = r["grasp"]
        t.add_row(str(r["rank"]), str(r["index"]), f"{g[0]:.1f}", f"{g[1]:.1f}", f"{g[2]:.1f}", f"{math.degrees(g[4]):.1f}",
                  f(r["network_score"]), f(r["s_c"]), f(r["s_o"]), f(r["s_h"]), f(r["s_g"]), r["reason"] or "")
    con = Console()
    con.print(t)
    s = doc["support"]
    sup = (f"table at {s['depth']:.4f} m" if s["kind"] == "table" else
           (f"plane 1/d = {s['a']:.3g} x + {s['b']:.3g} y + {s['c']:.4f} /m" if s["model"] == "inverse_depth" else
            f"plane d = {s['a']:.3g} x + {s['b']:.3g} y + {s['c']:.4f} m") + f" ({100 * s['inlier_share']:.0f} % inliers)")
    con.print(f"support: {sup}", highlight=False)
    c = doc["chosen"]
    if c is None:
        click.echo("gknet: warning: no valid candidate; nothing chosen", err=True)
    else:
        g = c["grasp"]
        con.print(f"chosen: #{c['index']} at ({g[0]:.1f}, {g[1]:.1f}), w {g[2]:.1f} px, theta {math.degrees(g[4]):.1f} deg: "
                  f"s_g {c['s_g']:.3f} = s_c {c['s_c']:.3f} + s_o {c['s_o']:.3f} + s_h {c['s_h']:.3f}", highlight=False)


# --------------------------------------------------------------------------------------------
# rerun
# --------------------------------------------------------------------------------------------

#: region classes of ``pick/chosen/regions``: id -> (label, RGBA)
REGION_CLASSES = {1: ("finger free", (0, 200, 0, 160)), 2: ("finger collision", (255, 0, 0, 190)),
                  3: ("interior occupied", (0, 160, 255, 150)), 4: ("interior empty", (255, 255, 255, 70))}


def _colour_map(values: "np.ndarray") -> "np.ndarray":  # noqa: F821
    """(H, W) floats in [0, 1], NaN transparent -> (H, W, 4) uint8 (OpenCV viridis)."""
    import cv2
    import numpy as np

    ok = np.isfinite(values)
    lut = cv2.applyColorMap(np.clip(np.nan_to_num(values) * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    rgba = np.dstack([lut[..., ::-1], np.where(ok, 200, 0).astype(np.uint8)])
    return np.ascontiguousarray(rgba)


def _save_recording(path: str, rgb: Any, depth: Any, support: Any, sc: Any, net_scores: list[float] | None) -> None:
    """Entity layout::

        pick                      AnnotationContext (static): classes of pick/chosen/regions
        pick/rgb                  Image (with --rgb)
        pick/depth                DepthImage, metres (NaN logged as 0)
        pick/support              DepthImage, the support surface's depth
        pick/candidates           LineStrips2D, every candidate rectangle (w x h), label "rank: s_g", rejected grey
        pick/candidates/centres   Points2D, coloured by s_g
        pick/chosen               LineStrips2D, the chosen grasp
        pick/chosen/fingers       LineStrips2D, its left and right finger rectangles
        pick/chosen/interior      LineStrips2D, the region between its fingers
        pick/chosen/regions       SegmentationImage, its finger pixels free / colliding, interior occupied / empty
        pick/scores/{s_c,s_o,s_h,s_g}  Image RGBA: each valid candidate's score painted on its interior rectangle
                                  (viridis, s_g divided by the sum of the weights), better candidates on top
        pick/info                 TextDocument (markdown)
    """
    import cv2
    import numpy as np
    import rerun as rr

    from gkdata.geometry import grasps_to_corners
    from gknet.scoring import SUPPORT_TOLERANCE, support_depth_at

    h, w = depth.shape
    rec = rr.RecordingStream("gknet-pick", recording_id=f"pick/{path}")
    rec.save(path)
    rec.log("pick", rr.AnnotationContext([rr.AnnotationInfo(id=k, label=lab, color=col) for k, (lab, col) in REGION_CLASSES.items()]),
            static=True)
    if rgb is not None:
        rec.log("pick/rgb", rr.Image(rgb, color_model="RGB"), static=True)
    rec.log("pick/depth", rr.DepthImage(np.nan_to_num(depth, nan=0.0).astype(np.float32), meter=1.0), static=True)
    yy, xx = np.mgrid[0:h, 0:w]
    sup = support_depth_at(support, xx, yy, (h, w)).astype(np.float32)
    rec.log("pick/support", rr.DepthImage(sup, meter=1.0), static=True)
    g = sc.grasps
    rank_of = np.empty(len(g), np.int64)
    rank_of[sc.ranking] = np.arange(1, len(g) + 1)
    if len(g):
        c = grasps_to_corners(g)
        strips = np.concatenate([c, c[:, :1]], axis=1)
        wsum = max(sc.weights.collision + sc.weights.occupancy + sc.weights.height, 1e-12)
        norm = np.nan_to_num(sc.total / wsum)
        colours = [(int(255 * (1 - v)), int(255 * v), 60) if ok else (128, 128, 128) for v, ok in zip(norm, sc.valid)]
        labels = [f"{rank_of[i]}: {sc.total[i]:.2f}" if sc.valid[i] else f"{rank_of[i]}: {sc.reason[i]}" for i in range(len(g))]
        rec.log("pick/candidates", rr.LineStrips2D(strips, colors=colours, labels=labels, draw_order=10.0), static=True)
        rec.log("pick/candidates/centres", rr.Points2D(g[:, :2], colors=colours, radii=rr.Radius.ui_points(3.0), draw_order=11.0),
                static=True)
        # per-candidate score maps, painted on the interior rectangles, worst first so the best end on top
        _, _, inner = sc.regions()
        order = [i for i in sc.ranking[::-1].tolist() if sc.valid[i]]
        for name, vals in (("s_c", sc.collision), ("s_o", sc.occupancy), ("s_h", sc.height), ("s_g", sc.total / wsum)):
            img = np.full((h, w), np.nan, np.float32)
            for i in order:
                cv2.fillPoly(img, [np.round(inner[i] * 16).astype(np.int32)], float(vals[i]), lineType=cv2.LINE_8, shift=4)
            rec.log(f"pick/scores/{name}", rr.Image(_colour_map(img), color_model="RGBA", draw_order=2.0), static=True)
    best = sc.best
    if best is not None:
        cb = grasps_to_corners(g[best : best + 1])
        rec.log("pick/chosen", rr.LineStrips2D(np.concatenate([cb, cb[:, :1]], 1), colors=(255, 220, 0),
                                               labels=[f"chosen: s_g {sc.total[best]:.3f}"], radii=rr.Radius.ui_points(2.0),
                                               draw_order=20.0), static=True)
        left, right, inner1 = sc.regions(best)
        fingers = np.concatenate([left, right])
        rec.log("pick/chosen/fingers", rr.LineStrips2D(np.concatenate([fingers, fingers[:, :1]], 1), colors=(255, 0, 0),
                                                       draw_order=21.0), static=True)
        rec.log("pick/chosen/interior", rr.LineStrips2D(np.concatenate([inner1, inner1[:, :1]], 1), colors=(0, 160, 255),
                                                        draw_order=21.0), static=True)
        seg = np.zeros((h, w), np.uint8)
        fmask = np.zeros((h, w), np.uint8)
        for poly in fingers:
            cv2.fillPoly(fmask, [np.round(poly * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        imask = np.zeros((h, w), np.uint8)
        cv2.fillPoly(imask, [np.round(inner1[0] * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        with np.errstate(invalid="ignore"):
            free = depth > sc.centre_depth[best]
            above = depth < sup - SUPPORT_TOLERANCE
        seg[(imask > 0) & above] = 3
        seg[(imask > 0) & ~above] = 4
        seg[(fmask > 0) & free] = 1
        seg[(fmask > 0) & ~free] = 2
        rec.log("pick/chosen/regions", rr.SegmentationImage(seg, draw_order=5.0), static=True)
    info = [f"# gknet pick", f"- candidates: {len(g)}, valid: {int(sc.valid.sum())}"]
    if best is not None:
        info.append(f"- chosen: rank 1, s_g {sc.total[best]:.3f} = s_c {sc.collision[best]:.3f} + s_o {sc.occupancy[best]:.3f} "
                    f"+ s_h {sc.height[best]:.3f}" + (f", network score {net_scores[best]:.3f}" if net_scores else ""))
    rec.log("pick/info", rr.TextDocument("\n".join(info), media_type=rr.MediaType.MARKDOWN), static=True)
    rec.flush()
    rec.disconnect()


COMMANDS = [pick]


def main(argv: list[str] | None = None) -> None:
    """Run ``pick`` on its own (``gknet`` registers it itself)."""
    pick(args=argv, prog_name="gknet pick")


if __name__ == "__main__":
    main()
