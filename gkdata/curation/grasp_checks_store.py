"""``gkdata check-grasps`` over a store: the rules of :mod:`gkdata.grasp_checks` on every
image, the findings stored as derived data, the JSON document, and their measure against the
per-grasp defects a synthetic dataset planted.

Stored layout (one rewrite of the store, crash-safe as ``render-gt``'s: :func:`gkdata.store.
write_derived_groups`)::

    /derived/grasp_ids              keys (S,), offsets (S + 1,), ids (N,) content ids
                                    attrs: grasp_id_version
    /derived/grasp_check_<rule>     keys (S,), offsets (S + 1,), score (N,) float32, flag (N,) bool
                                    attrs: rule, checks_version, settings (every threshold), score,
                                    flags, reason, ids_digest (sha1 of the ids it was computed on),
                                    summary {grasps, checked, flagged}

Grasps are concatenated over the samples in store order; sample ``i`` holds rows
``offsets[i]:offsets[i + 1]``, in the sample's stored order. A rule not run keeps its older group.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gkdata.grasp_checks import CHECKS_VERSION, RULE_NAMES, RULES, CheckSettings, check_grasps, object_map
from gkdata.grasp_ids import GRASP_ID_VERSION, grasp_ids

__all__ = [
    "CHECKS_FORMAT",
    "CHECKS_FORMAT_VERSION",
    "GraspChecks",
    "check_store",
    "write_grasp_checks",
    "read_grasp_checks",
    "checks_json",
    "measure_planted",
    "PLANTED_KIND_RULES",
]

CHECKS_FORMAT = "gkdata-grasp-checks"

#: the rule each per-grasp defect of ``gkdata synth --grasp-defects`` (:data:`gkdata.synth.
#: GRASP_DEFECTS`) is made to trip; None: a removed grasp (for the model's suggestions)
PLANTED_KIND_RULES: dict[str, str | None] = {
    "off_object": "off_object",
    "turned": "jaw_on_object",
    "shrunk": "cannot_close",
    "duplicate": "near_duplicate",
    "near_duplicate": "near_duplicate",
    "degenerate": "degenerate",
    "missing": None,
}
CHECKS_FORMAT_VERSION = "1.0"


@dataclass
class GraspChecks:
    """The findings of one run. S samples, N grasps in all.

    ``keys`` (S,); ``offsets`` (S + 1,) int64; ``ids`` (N,) content ids; ``objects`` (S,) where
    each image's object map came from (``mask``, ``depth``, ``none``); ``scores`` / ``flags``:
    ``rule -> (N,)`` float32 / bool for the rules run; ``settings``; ``seconds`` of checking."""

    keys: list[str]
    offsets: np.ndarray
    ids: list[str]
    objects: list[str]
    scores: dict[str, np.ndarray]
    flags: dict[str, np.ndarray]
    settings: CheckSettings
    seconds: float = 0.0
    store: str = ""
    rules: tuple[str, ...] = field(default=RULE_NAMES)

    def checked(self, rule: str) -> np.ndarray:
        """(N,) bool: grasps the rule could judge (an object rule skips images without an object)."""
        return np.isfinite(self.scores[rule]) | (not RULES[rule].needs_object)

    def ids_digest(self) -> str:
        return hashlib.sha1("\n".join(self.ids).encode()).hexdigest()


def check_store(
    store: Any,
    settings: CheckSettings,
    rules: Sequence[str] = RULE_NAMES,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> GraspChecks:
    """Run ``rules`` on every image of ``store`` (a :class:`gkdata.store.Store`). Reads each
    sample's grasps and its mask; the image size
    comes from those, or the rgb array's stored shape. A sample without a mask (Cornell) has its
    depth and rgb read for the object map (:func:`gkdata.grasp_checks.object_map`)."""
    for r in rules:
        if r not in RULES:
            raise ValueError(f"unknown rule {r!r}; expected some of {', '.join(RULE_NAMES)}")
    rules = tuple(r for r in RULE_NAMES if r in rules)
    need_object = any(RULES[r].needs_object for r in rules)
    keys = list(store.keys)
    parts: dict[str, list[np.ndarray]] = {r: [] for r in rules}
    flags: dict[str, list[np.ndarray]] = {r: [] for r in rules}
    ids: list[str] = []
    objects: list[str] = []
    counts = [0]
    t0 = time.perf_counter()
    for i, key in enumerate(keys):
        d = store.read(key, ("mask", "grasps") if need_object else ("grasps",), writeable=False)
        grasps = d["grasps"] if d["grasps"] is not None else np.zeros((0, 5), np.float32)
        mask = d.get("mask")
        depth = rgb = None
        if need_object and mask is None:  # Cornell: the table's surface and colour
            more = store.read(key, ("depth", "rgb"), writeable=False)
            depth, rgb = more["depth"], more["rgb"]
        if mask is not None:
            shape = mask.shape[:2]
        elif rgb is not None:
            shape = rgb.shape[:2]
        else:
            arr = store.group(key)["rgb"]
            shape = tuple(int(x) for x in arr.attrs.get("shape", arr.shape))[:2]
        obj, source = object_map(mask, depth, settings, rgb) if need_object else (None, "none")
        res = check_grasps(grasps, obj, shape, settings, rules)
        for r in rules:
            parts[r].append(res[r][0])
            flags[r].append(res[r][1])
        ids += grasp_ids(key, grasps)
        objects.append(source)
        counts.append(len(grasps))
        if progress:
            progress(i + 1, len(keys))
    return GraspChecks(
        keys=keys,
        offsets=np.cumsum(counts).astype(np.int64),
        ids=ids,
        objects=objects,
        scores={r: np.concatenate(parts[r]) if keys else np.zeros(0, np.float32) for r in rules},
        flags={r: np.concatenate(flags[r]) if keys else np.zeros(0, bool) for r in rules},
        settings=settings,
        seconds=time.perf_counter() - t0,
        store=str(getattr(store, "path", "")),
        rules=rules,
    )


def _rule_summary(c: GraspChecks, rule: str) -> dict[str, int]:
    return {
        "grasps": len(c.ids),
        "checked": int(c.checked(rule).sum()),
        "flagged": int(c.flags[rule].sum()),
    }


def write_grasp_checks(path: Any, c: GraspChecks) -> None:
    """Store the findings in the store file at ``path`` (module docstring), in one atomic rewrite."""
    from gkdata.store import write_derived_groups

    keys = np.asarray(c.keys, dtype=object)
    groups: dict[str, tuple[dict[str, np.ndarray], dict[str, Any]]] = {
        "grasp_ids": (
            {"keys": keys, "offsets": c.offsets, "ids": np.asarray(c.ids, dtype=object)},
            {"grasp_id_version": GRASP_ID_VERSION},
        )
    }
    digest = c.ids_digest()
    for r in c.rules:
        rule = RULES[r]
        groups[f"grasp_check_{r}"] = (
            {"keys": keys, "offsets": c.offsets, "score": c.scores[r], "flag": c.flags[r]},
            {
                "rule": r,
                "checks_version": CHECKS_VERSION,
                "settings": c.settings.to_dict(),
                "score": rule.score,
                "flags": rule.flags,
                "reason": rule.reason,
                "ids_digest": digest,
                "summary": _rule_summary(c, r),
            },
        )
    write_derived_groups(path, groups)


def read_grasp_checks(store: Any) -> GraspChecks | None:
    """The findings stored in ``store`` (a :class:`gkdata.store.Store`) by
    :func:`write_grasp_checks`, every rule whose group is there and was computed on the store's
    current grasps (its ``ids_digest`` matches ``/derived/grasp_ids``, whose keys are the
    store's); None when nothing was stored or the ids are stale (the store's samples changed:
    run check-grasps again). ``objects`` are not stored (``""`` each); ``settings`` are those of
    the first rule read."""
    from gkdata.store import read_derived

    got = read_derived(store, "grasp_ids")
    if got is None:
        return None
    arrays, _ = got
    keys = [str(k) for k in arrays["keys"]]
    if keys != list(store.keys):
        return None
    ids = [str(i) for i in arrays["ids"]]
    digest = hashlib.sha1("\n".join(ids).encode()).hexdigest()
    scores, flags, settings = {}, {}, None
    for r in RULE_NAMES:
        part = read_derived(store, f"grasp_check_{r}")
        if part is None or part[1].get("ids_digest") != digest:
            continue
        scores[r] = np.asarray(part[0]["score"], np.float32)
        flags[r] = np.asarray(part[0]["flag"], bool)
        settings = settings or CheckSettings(**part[1]["settings"])
    if not scores:
        return None
    return GraspChecks(
        keys=keys,
        offsets=np.asarray(arrays["offsets"], np.int64),
        ids=ids,
        objects=[""] * len(keys),
        scores=scores,
        flags=flags,
        settings=settings or CheckSettings(),
        store=str(getattr(store, "path", "")),
        rules=tuple(scores),
    )


def _num(v: float) -> float | None:
    """JSON has no inf / NaN: None."""
    return float(v) if np.isfinite(v) else None


def checks_json(c: GraspChecks) -> dict[str, Any]:
    """The ``--json`` document (schemas/grasp-checks.schema.json): the rules with their counts,
    every image with its counts per rule, and every flagged grasp with its id, stored index,
    the rules that flag it and its score under every rule run."""
    images = []
    for i, key in enumerate(c.keys):
        a, b = int(c.offsets[i]), int(c.offsets[i + 1])
        findings = []
        for j in range(a, b):
            hit = [r for r in c.rules if c.flags[r][j]]
            if hit:
                findings.append(
                    {
                        "id": c.ids[j],
                        "index": j - a,
                        "rules": hit,
                        "scores": {r: _num(c.scores[r][j]) for r in c.rules},
                    }
                )
        images.append(
            {
                "key": key,
                "object": c.objects[i],
                "grasps": b - a,
                "flagged": {r: int(c.flags[r][a:b].sum()) for r in c.rules},
                "findings": findings,
            }
        )
    any_flag = np.zeros(len(c.ids), bool)
    for r in c.rules:
        any_flag |= c.flags[r]
    return {
        "format": CHECKS_FORMAT,
        "format_version": CHECKS_FORMAT_VERSION,
        "store": c.store,
        "checks_version": CHECKS_VERSION,
        "grasp_id_version": GRASP_ID_VERSION,
        "settings": c.settings.to_dict(),
        "rules": [
            {
                "name": r,
                "score": RULES[r].score,
                "flags": RULES[r].flags,
                "reason": RULES[r].reason,
                **_rule_summary(c, r),
            }
            for r in c.rules
        ],
        "images": images,
        "totals": {
            "images": len(c.keys),
            "grasps": len(c.ids),
            "flagged_grasps": int(any_flag.sum()),
            "images_with_findings": int(
                sum(
                    bool(any_flag[int(c.offsets[i]) : int(c.offsets[i + 1])].any())
                    for i in range(len(c.keys))
                )
            ),
            "seconds": round(c.seconds, 4),
            "images_per_second": round(len(c.keys) / c.seconds, 1) if c.seconds > 0 else None,
        },
    }


def measure_planted(manifest: dict[str, Any], c: GraspChecks) -> dict[str, dict[str, Any]]:
    """Precision and recall of every rule against the per-grasp defects a synthetic dataset
    planted (``gkdata synth --grasp-defects``; the truth is the manifest's, matched by content id).

    For rule R: recall = planted grasps of the kinds made to trip R (:data:`PLANTED_KIND_RULES`) that
    R flags / those planted; precision = grasps R flags that carry any
    planted defect / grasps R flags (a clean grasp flagged is a false alarm; a planted grasp of
    another kind that R also flags -- a shrunk opening whose fingers now land on the object -- is
    a real defect found, not a false alarm). Only grasps R could check count. Returns ``rule ->
    {planted, found, flagged, true_flags, precision, recall}`` (None where undefined)."""
    kind_of: dict[tuple[str, str], str] = {}
    for img in manifest["images"]:
        for d in img.get("grasp_defects", []):
            kind_of[(img["key"], d["id"])] = d["kind"]
    key_of = np.repeat(np.arange(len(c.keys)), np.diff(c.offsets))
    kinds = [kind_of.get((c.keys[k], gid)) for k, gid in zip(key_of.tolist(), c.ids)]
    defective = np.array([k is not None for k in kinds], bool)
    out = {}
    for r in c.rules:
        targets = np.array([k is not None and PLANTED_KIND_RULES[k] == r for k in kinds], bool)
        ok = c.checked(r)
        f = c.flags[r] & ok
        planted = int((targets & ok).sum())
        found = int((targets & f).sum())
        flagged = int(f.sum())
        true_flags = int((defective & f).sum())
        out[r] = {
            "planted": planted,
            "found": found,
            "flagged": flagged,
            "true_flags": true_flags,
            "precision": true_flags / flagged if flagged else None,
            "recall": found / planted if planted else None,
        }
    return out
