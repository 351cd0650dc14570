"""gkdata check-grasps: the five geometric rules on hand-computed cases, content ids, the findings
stored in the store and printed as JSON, and the rules' precision / recall against the per-grasp
defects `gkdata synth --grasp-defects` plants (truth from the manifest, never from the checker)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from gkcli.gkdata_cli import cli
from gkdata.curation.grasp_checks_store import (
    PLANTED_KIND_RULES,
    check_store,
    measure_planted,
    read_grasp_checks,
    write_grasp_checks,
)
from gkdata.grasp_checks import RULE_NAMES, CheckSettings, check_grasps, fit_table_surface, object_map
from gkdata.grasp_ids import grasp_ids
from gkdata.ingest import IngestOptions, ingest
from gkdata.schemas import load_schema, validate
from gkdata.store import StoreError, open_store, read_derived, validate_store
from gkdata.synth import GRASP_DEFECTS, SynthOptions, synth_dataset

S = CheckSettings()

# a 100 x 100 image; the object: columns 40..59 (20 px wide), rows 30..69 (40 px tall)
OBJ = np.zeros((100, 100), np.uint8)
OBJ[30:70, 40:60] = 1


def g(*rows: tuple[float, ...]) -> np.ndarray:
    return np.asarray(rows, np.float32).reshape(-1, 5)


def run(grasps: np.ndarray, obj: np.ndarray | None = OBJ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return check_grasps(grasps, obj, (100, 100), S)


def test_a_good_grasp_passes_every_rule_with_hand_computed_scores() -> None:
    # across the object's 20 px width with a 30 px opening, jaw 10: fingers at x 34.5 and 64.5
    r = run(g((49.5, 50, 30, 10, 0)))
    assert r["off_object"][0][0] == 1.0  # the middle half (x 42..57) all on the object
    assert r["jaw_on_object"][0][0] == 0.0  # the footprints (x < 34.5 - 1.5, x > 64.5 + 1.5) are off it
    # extent 20 px / opening 30 px, within one sample step (60 / 64 px)
    assert abs(r["cannot_close"][0][0] - 20 / 30) <= 60 / 64 / 30 + 1e-6
    # degenerate margin: min(w - 2, h - 1, nearest corner to the border) = min(28, 9, 34.5) = 9
    assert r["degenerate"][0][0] == pytest.approx(9.0)
    assert r["near_duplicate"][0][0] == np.inf
    assert not any(f[0] for _, f in r.values())


def test_each_planted_mistake_trips_its_rule() -> None:
    grasps = g(
        (15, 50, 30, 10, 0),  # 0: off the object: nothing between the fingers
        (49.5, 50, 30, 10, math.pi / 2 - 1e-3),  # 1: turned: closing along the 40 px side
        (49.5, 50, 10, 10, 0),  # 2: shrunk: a 10 px opening on a 20 px wide object
        (49.5, 50, 1.0, 10, 0),  # 3: degenerate opening (1 px < 2 px)
        (92, 50, 20, 10, 0),  # 4: partly outside: corner at x = 102 > 99
    )
    r = run(grasps)
    score = {k: v[0] for k, v in r.items()}
    flag = {k: v[1] for k, v in r.items()}
    assert score["off_object"][0] == 0 and flag["off_object"][0]
    assert score["cannot_close"][0] == 0 and flag["cannot_close"][0]  # no object on the segment
    assert score["jaw_on_object"][1] == 1.0 and flag["jaw_on_object"][1]  # fingers at y 35 and 65: inside
    # turned: the object's 40 px run along the closing axis / 30 px opening = 1.33 (one step of 60/64 px)
    assert abs(score["cannot_close"][1] - 40 / 30) <= 60 / 64 / 30 + 1e-6 and flag["cannot_close"][1]
    # shrunk: the run reaches the window's ends (|s| <= w = 10 px): clipped at 2
    assert score["cannot_close"][2] == 2.0 and flag["cannot_close"][2]
    assert score["degenerate"][3] == pytest.approx(-1.0) and flag["degenerate"][3]
    assert score["degenerate"][4] == pytest.approx(99 - 102) and flag["degenerate"][4]
    assert not flag["degenerate"][:3].any() and not flag["near_duplicate"].any()


def test_near_duplicates_later_one_flagged_jaw_size_variants_are_not() -> None:
    grasps = g(
        (20, 20, 10, 5, 0.0),
        (20, 20, 10, 8, 0.0),  # a jaw-size variant of 0: one grasp
        (21.0, 20, 10.5, 5, math.radians(4)),  # 1 px, 4 degrees, 5 % from 0: a near duplicate
        (20, 20, 10, 5, 0.0),  # an exact repeat of 0
        (24.5, 20, 10, 5, 0.0),  # 4.5 px away: not one
        (20, 20, 10, 5, math.radians(-7)),  # 7 degrees from 0 (11 from 2): not one
        (20, 20, 12, 5, 0.0),  # opening 20 % wider: not one
    )
    score, flag = run(grasps, None)["near_duplicate"]
    assert flag.tolist() == [False, False, True, True, False, False, False]
    assert score[2] == pytest.approx(1.0) and score[3] == 0.0
    # the order decides which copy is flagged: the earlier one never is
    score2, flag2 = run(grasps[[2, 0]], None)["near_duplicate"]
    assert flag2.tolist() == [False, True]


def test_object_rules_skip_an_image_without_object() -> None:
    r = run(g((49.5, 50, 30, 10, 0)), None)
    for name in ("off_object", "jaw_on_object", "cannot_close"):
        assert np.isnan(r[name][0][0]) and not r[name][1][0]


def test_table_surface_and_object_from_depth() -> None:
    # a range image of a flat table seen from 1 m (a bowl: sqrt(1 + x^2 + y^2)) with a 3 cm box
    h, w = 120, 160
    yy, xx = np.mgrid[0:h, 0:w]
    depth = np.sqrt(1 + ((xx - 80) / 300.0) ** 2 + ((yy - 60) / 300.0) ** 2).astype(np.float32)
    depth[40:70, 60:90] -= 0.03
    depth[0:5, :] = np.nan
    t = fit_table_surface(depth)
    assert t is not None and t.inlier_share > 0.9
    resid = np.abs(t.depth_map((h, w)) - depth)[np.isfinite(depth)]
    assert np.median(resid) < 1e-3
    obj, source = object_map(None, depth, S)
    assert source == "depth" and obj is not None
    box = np.zeros((h, w), bool)
    box[40:70, 60:90] = True
    assert (obj == box).mean() > 0.99
    # a flat dark object (no height) on a white table: seen by its colour only
    rgb = np.full((h, w, 3), 230, np.uint8)
    rgb[10:20, 10:40] = (30, 30, 40)
    obj2, source2 = object_map(None, depth, S, rgb)
    assert source2 == "depth+colour" and obj2[10:20, 10:40].all() and obj2[box].all()
    assert obj2.sum() == box.sum() + 300
    obj3, source3 = object_map(None, None, S, rgb)
    assert source3 == "colour" and obj3.sum() == 300


def test_grasp_ids_name_content_not_position() -> None:
    a = g((10, 20, 30, 5, 0.1), (11, 20, 30, 5, 0.1), (10, 20, 30, 5, 0.1))
    ids = grasp_ids("k", a)
    assert ids[0] != ids[1] and ids[2] == ids[0] + "~2"  # an exact repeat: the digest, suffixed
    assert grasp_ids("k", a[[1, 0]]) == [ids[1], ids[0]]  # reordering keeps each grasp's id
    assert grasp_ids("other", a)[0] != ids[0]  # the image is part of the name
    b = a.copy()
    b[0, 0] += 0.001  # below the 0.01 px step: the same id
    assert grasp_ids("k", b)[0] == ids[0]
    b[0, 0] += 0.02
    assert grasp_ids("k", b)[0] != ids[0]
    assert all(len(i.split("~")[0]) == 12 and int(i.split("~")[0], 16) >= 0 for i in ids)


def test_every_planted_kind_has_a_rule_or_is_a_removal() -> None:
    assert set(PLANTED_KIND_RULES) == set(GRASP_DEFECTS)
    assert {r for r in PLANTED_KIND_RULES.values() if r} == set(RULE_NAMES)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    root = tmp_path_factory.mktemp("gchk")
    m = synth_dataset(
        SynthOptions(
            "jacquard",
            60,
            str(root / "src"),
            seed=7,
            size=320,
            defect_fraction=0.0,
            grasp_defect_rate=0.2,
            compression="none",
        )
    )
    ingest(IngestOptions("jacquard", str(root / "src"), str(root / "p.h5")))
    return root, m


def test_rules_find_the_planted_defects(planted) -> None:
    root, m = planted
    c = check_store(open_store(root / "p.h5"), S)
    res = measure_planted(m, c)
    total = sum(1 for i in m["images"] for d in i["grasp_defects"])
    assert total >= 200
    for rule, v in res.items():
        assert v["planted"] >= 15, (rule, v)
        assert v["precision"] >= 0.9 and v["recall"] >= 0.9, (rule, v)
    # the truth names stored grasps: every planted id is a grasp of its image, at its line
    for img in m["images"]:
        ids = c.ids[int(c.offsets[c.keys.index(img["key"])]) : int(c.offsets[c.keys.index(img["key"]) + 1])]
        for d in img["grasp_defects"]:
            assert ids[d["line"]] == d["id"]
            if "of" in d:
                assert d["of"] < d["line"]


def test_synth_without_grasp_defects_is_unchanged_and_with_them_touches_only_grasp_lines(
    tmp_path: Path,
) -> None:
    base = SynthOptions("jacquard", 4, str(tmp_path / "a"), seed=2, size=192, compression="none")
    m0 = synth_dataset(base)
    from dataclasses import replace

    m1 = synth_dataset(replace(base, out=str(tmp_path / "b"), grasp_defect_rate=0.3))
    assert m0["format_version"] == "1.0" and "grasp_defect_rate" not in m0
    assert m1["format_version"] == "1.1" and m1["grasp_defect_rate"] == 0.3
    assert all("grasp_defects" not in i for i in m0["images"])
    assert validate(m1, load_schema("synth-manifest")) == []
    for p in sorted((tmp_path / "a").rglob("*")):
        if p.is_file() and p.name != "manifest.json":
            q = tmp_path / "b" / p.relative_to(tmp_path / "a")
            if not p.name.endswith("_grasps.txt"):  # images, masks, depths: byte for byte
                assert p.read_bytes() == q.read_bytes(), p
    for i0, i1 in zip(m0["images"], m1["images"]):
        old = (tmp_path / "a" / i0["object_id"] / f"{i0['key']}_grasps.txt").read_text().splitlines()
        new = (tmp_path / "b" / i1["object_id"] / f"{i1['key']}_grasps.txt").read_text().splitlines()
        planted = {d["line"] for d in i1["grasp_defects"]}
        kept = [ln for j, ln in enumerate(new) if j not in planted]
        # every line not planted is one of the original lines, in the original order
        it = iter(old)
        assert all(any(ln == o for o in it) for ln in kept)
        assert len(new) == len(kept) + len(planted)
        assert len(old) == len(kept) + len(i1["missing_grasps"]) + i1["thinned_lines"] + sum(
            d["kind"] not in ("duplicate", "near_duplicate") for d in i1["grasp_defects"]
        )


def test_cli_stores_findings_and_prints_schema_valid_json(planted, tmp_path: Path) -> None:
    root, _ = planted
    store = tmp_path / "s.h5"
    store.write_bytes((root / "p.h5").read_bytes())
    r = CliRunner().invoke(cli, ["check-grasps", str(store), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    schema = load_schema("grasp-checks")
    assert validate(doc, schema) == []
    hit = next(i for i in doc["images"] if i["findings"])
    for path, value in (
        (("totals",), None),
        (("rules", 0, "name"), "smudged"),
        (("settings", "dup_distance"), "3"),
    ):
        bad = json.loads(json.dumps(doc))
        node = bad
        for p in path[:-1]:
            node = node[p]
        if value is None:
            del node[path[-1]]
        else:
            node[path[-1]] = value
        assert validate(bad, schema) != [], path
    bad = json.loads(json.dumps(doc))
    next(i for i in bad["images"] if i["key"] == hit["key"])["findings"][0]["id"] = "not-an-id"
    assert validate(bad, schema) != []
    assert validate_store(str(store)) == []  # the rewritten file is still a valid store
    with h5py.File(store) as h:
        assert {f"grasp_check_{n}" for n in RULE_NAMES} | {"grasp_ids"} <= set(h["derived"])
    arrays, attrs = read_derived(open_store(store), "grasp_check_near_duplicate")
    assert attrs["settings"]["dup_distance"] == S.dup_distance and attrs["checks_version"]
    flagged = int(arrays["flag"].sum())
    assert flagged == next(x["flagged"] for x in doc["rules"] if x["name"] == "near_duplicate") > 0
    n_find = sum(len(i["findings"]) for i in doc["images"])
    assert n_find == doc["totals"]["flagged_grasps"] > 0
    # read back: the same findings, and the same ids the checker names
    back = read_grasp_checks(open_store(store))
    fresh = check_store(open_store(store), S)
    assert back is not None and back.ids == fresh.ids and back.keys == fresh.keys
    for name in RULE_NAMES:
        assert np.array_equal(back.flags[name], fresh.flags[name])
        assert np.array_equal(back.scores[name], fresh.scores[name], equal_nan=True)
    # the terminal tables: every rule, the images with findings, in 80 columns
    r = CliRunner().invoke(cli, ["check-grasps", str(store)])
    assert r.exit_code == 0, r.output
    assert max(len(line) for line in r.output.splitlines()) <= 80
    assert all(name in r.output for name in RULE_NAMES)
    assert f"images with findings: {sum(bool(i['findings']) for i in doc['images'])} of 60" in r.output
    shown = [i["key"] for i in doc["images"] if i["findings"]][:20]  # IMAGES_SHOWN, each key whole
    assert shown and set(shown) <= set(r.output.split())
    # one rule again: the others' groups stay as they were; --strict exits 1 on findings
    r = CliRunner().invoke(cli, ["check-grasps", str(store), "--rule", "degenerate", "--strict"])
    assert r.exit_code == 1, r.output
    again, _ = read_derived(open_store(store), "grasp_check_near_duplicate")
    assert np.array_equal(again["flag"], arrays["flag"])
    # the recording: each image with findings, each rule's flagged grasps labelled with id and score
    rrd = tmp_path / "f.rrd"
    r = CliRunner().invoke(
        cli, ["check-grasps", str(store), "--rule", "near_duplicate", "--save-rrd", str(rrd)]
    )
    assert r.exit_code == 0, r.output
    import rerun as rr

    labels = {}
    for chunk in rr.chunk.RrdReader(rrd).stream():
        if chunk.entity_path.endswith("/findings/near_duplicate"):
            batch = chunk.to_record_batch()
            col = next(n for n in batch.schema.names if n.endswith("Text") or "labels" in n)
            labels[chunk.entity_path.split("/")[2]] = batch.column(col).to_pylist()[0]
    want = {
        i["key"]: [f["id"] for f in i["findings"] if "near_duplicate" in f["rules"]] for i in doc["images"]
    }
    want = {k: v for k, v in want.items() if v}
    assert {k: [t.split()[0] for t in v] for k, v in labels.items()} == want
    r = CliRunner().invoke(cli, ["check-grasps", str(tmp_path / "nope.h5")])
    assert r.exit_code == 2
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    r = CliRunner().invoke(cli, ["check-grasps", str(bad)])
    assert r.exit_code == 3 and "Traceback" not in r.output


def test_real_samples(samples: Path, tmp_path: Path) -> None:
    ingest(IngestOptions("jacquard", str(samples / "jacquard"), str(tmp_path / "j.h5")))
    ingest(IngestOptions("cornell", str(samples / "cornell"), str(tmp_path / "c.h5")))
    cj = check_store(open_store(tmp_path / "j.h5"), S)
    cc = check_store(open_store(tmp_path / "c.h5"), S)
    assert len(cj.ids) == 941 and set(cj.objects) == {"mask"}
    # depth TIFFs for 6 frames: depth and colour there, colour alone in the other 9
    assert cc.objects.count("depth+colour") == 6 and cc.objects.count("colour") == 9
    # no real grasp is degenerate or a near duplicate of another (jaw-size variants are not)
    for c in (cj, cc):
        assert not c.flags["degenerate"].any() and not c.flags["near_duplicate"].any()
    # ids survive a re-ingest
    ingest(IngestOptions("jacquard", str(samples / "jacquard"), str(tmp_path / "j2.h5")))
    assert check_store(open_store(tmp_path / "j2.h5"), S, ("degenerate",)).ids == cj.ids


def test_a_failed_write_leaves_the_store_as_it_was(planted, tmp_path: Path) -> None:
    root, _ = planted
    store = tmp_path / "s.h5"
    store.write_bytes((root / "p.h5").read_bytes())
    before = store.read_bytes()
    c = check_store(open_store(store), S, ("degenerate",))
    # a value HDF5 cannot hold (a NUL in a string), met once the samples are copied to the new file
    c.ids[-1] = "bad\x00id"
    with pytest.raises(StoreError):
        write_grasp_checks(store, c)
    assert store.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["s.h5"]
    assert read_grasp_checks(open_store(store)) is None


def test_synth_command_plants_and_counts_grasp_defects(tmp_path: Path) -> None:
    out = tmp_path / "d"
    args = [
        "synth",
        "--format",
        "jacquard",
        "-n",
        "3",
        "--size",
        "192",
        "-o",
        str(out),
        "--compression",
        "none",
    ]
    r = CliRunner().invoke(cli, [*args, "--grasp-defects", "0.3", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.output)
    m = json.loads((out / "manifest.json").read_text())
    planted = [d["kind"] for i in m["images"] for d in i["grasp_defects"]]
    assert sum(summary["grasp_defects"].values()) == len(planted) > 0
    assert summary["missing_grasps"] == sum(len(i["missing_grasps"]) for i in m["images"])
    r = CliRunner().invoke(cli, [*args[:-4], "-o", str(tmp_path / "e"), "--json"])
    assert r.exit_code == 0 and "grasp_defects" not in json.loads(r.output)
