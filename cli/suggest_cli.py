"""``gknet suggest``: a checkpoint's grasps for every image of a store, matched against the
annotations and stored in the store (:func:`gknet.suggest.run_suggest`). Registered on the
``gknet`` group from :data:`COMMANDS`."""

from __future__ import annotations

from typing import Any

import click

from gkdata.curation.suggestions import DEFAULT_IOU, DEFAULT_MIN_SCORE, DEFAULT_TOP

from .common import EXIT_IO, EXIT_USAGE, count, device_or_exit, fail, print_json, print_rows, with_progress
from .tables import fits, format_table, output_width, wrap

__all__ = ["suggest_cmd", "COMMANDS"]

#: images listed on the terminal (--json lists all)
IMAGES_SHOWN = 20


def _image_rows(doc: dict[str, Any]) -> tuple[list[str], list[list[str]], int]:
    """The images to review first: unmatched ones, then those with candidates (most first)."""
    todo = [im for im in doc["images"] if im["status"] == "ok" and (not im["matched"] or im["candidates"])]
    todo.sort(key=lambda im: (bool(im["matched"]), -len(im["candidates"]), -im["unsupported"]))
    rows = []
    for im in todo[:IMAGES_SHOWN]:
        best = "-" if im["best_iou"] is None else f"{im['best_iou']:.2f}"
        rows.append(
            [
                im["key"],
                str(im["annotations"]),
                str(im["predictions"]),
                best,
                "no" if not im["matched"] else "yes",
                str(im["unsupported"]),
                str(len(im["candidates"])),
            ]
        )
    return ["image", "annot", "pred", "best", "match", "unsup", "cand"], rows, len(todo)


def _print(doc: dict[str, Any]) -> None:
    width = output_width()
    tot, st, ck = doc["totals"], doc["settings"], doc["checkpoint"]
    iou, ms = st["iou"], st["min_score"]
    click.echo(
        "\n".join(
            wrap(
                f"suggest {doc['store']}: {ck['arch']} at {ck['input_size']} px, top {st['top']} per image "
                f"(checkpoint {ck['path']}, sha256 {ck['sha256'][:12]}); a match: IoU above {iou:g} and angles "
                f"within {st['angle_deg']:g} degrees",
                width,
            )
        )
    )
    headers, rows, n = _image_rows(doc)
    if rows:
        lines = format_table(headers, rows, align="lrrrlrr")
        if not fits(lines, width):  # a long key: one line per image, the counts below it
            lines = []
            for r in rows:
                lines.append(r[0])
                lines.append("  " + ", ".join(f"{h} {v}" for h, v in zip(headers[1:], r[1:])))
        click.echo(f"\nimages to review ({n}; unmatched first, then most candidates):")
        click.echo("\n".join(lines))
    out = [
        (
            "images",
            f"{tot['images']} ({tot['bad_samples']} bad sample{'' if tot['bad_samples'] == 1 else 's'} skipped)",
        ),
        (
            "unmatched",
            f"{count(tot['images_unmatched'], 'image')} where no prediction matches any annotation "
            f"({tot['images_unmatched_without_annotations']} without annotations)",
        ),
        (
            "unsupported",
            f"{tot['annotations_unsupported']} of {tot['annotations']} annotations that no prediction matches",
        ),
        (
            "candidates",
            f"{tot['missing_label_candidates']} predictions scored {ms:g} or more that no annotation "
            f"matches (missing labels?), in {count(tot['images_with_candidates'], 'image')}",
        ),
        (
            "speed",
            f"{tot['seconds']:.1f} s, {tot['images_per_second'] or 0:.1f} images/s "
            f"({tot['network_seconds']:.1f} s in the network's prediction path)",
        ),
        ("stored", "/derived/suggestions in the store"),
    ]
    if n > IMAGES_SHOWN:
        out.insert(0, ("not shown", f"{n - IMAGES_SHOWN} more images to review (--json lists all)"))
    if doc["bad_samples"]:
        names = ", ".join(b["key"] for b in doc["bad_samples"][:10])
        more = len(doc["bad_samples"]) - 10
        out.append(
            (
                "bad samples",
                names
                + (f", ... ({more} more)" if more > 0 else "")
                + f" (first: {doc['bad_samples'][0]['reason']})",
            )
        )
    click.echo("")
    print_rows("", out)


@click.command("suggest", context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option(
    "--checkpoint",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Checkpoint whose grasps are suggested.",
)
@click.option(
    "--store",
    "store",
    required=True,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Store to suggest grasps for; the suggestions are stored in it.",
)
@click.option(
    "--iou",
    default=DEFAULT_IOU,
    show_default=True,
    type=click.FloatRange(0, 1, max_open=True),
    help="A prediction matches an annotation when their rectangles' IoU is above this and their angles "
    "differ by less than 30 degrees (Jacquard V2 sends images without any match to a person at 0.2; "
    "the paper's metric uses 0.25).",
)
@click.option(
    "--top",
    default=DEFAULT_TOP,
    show_default=True,
    type=click.IntRange(1, 100),
    help="Distinct grasps the model suggests per image, best first.",
)
@click.option(
    "--min-score",
    default=DEFAULT_MIN_SCORE,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="A prediction scored at least this (the decoder's ranking score, 0 to 1) that no annotation "
    "matches is a missing-label candidate.",
)
@click.option("--device", default="auto", show_default=True, help="auto, cpu or cuda.")
@click.option(
    "--json", "as_json", is_flag=True, help="Print everything as JSON (schemas/suggestions.schema.json)."
)
def suggest_cmd(
    checkpoint: str, store: str, iou: float, top: int, min_score: float, device: str, as_json: bool
) -> None:
    """Suggest the model's grasps for every image of STORE and match them against its annotations.

    Per image: the checkpoint's top-K distinct grasps (as gknet predict makes them, in the image's
    pixels, h the checkpoint's fixed jaw size), each annotation's best IoU over them and each
    prediction's best IoU over the annotations (only pairs whose angles differ by less than 30
    degrees count). Stored crash-safely in the store as /derived/suggestions, with the checkpoint's
    identity (file sha256, architecture, training store, input size), for the per-grasp review.
    The summary counts the images where no prediction matches any annotation, the annotations no
    prediction supports and the confident predictions no annotation covers (missing-label
    candidates). A sample the network cannot take (no rgb or depth, arrays that cannot be read)
    is skipped, named and counted.

    Exit codes: 0 done; 2 usage error; 3 the checkpoint or the store could not be read, or the
    store could not be rewritten.
    """
    from gkdata.store import StoreError
    from gknet.checkpoint import CheckpointError
    from gknet.suggest import run_suggest

    dev = device_or_exit("gknet", device)
    try:
        s = with_progress(
            lambda cb: run_suggest(
                checkpoint,
                store,
                top=top,
                iou=iou,
                min_score=min_score,
                device=dev,
                progress=lambda d, n: cb("suggest", d, n),
            ),
            quiet=as_json,
        )
    except (CheckpointError, StoreError, OSError) as exc:
        fail("gknet", str(exc), EXIT_IO)
    except ValueError as exc:
        fail("gknet", str(exc), EXIT_USAGE)
    from gkdata.curation.suggestions import suggestions_json

    doc = suggestions_json(s)
    if as_json:
        print_json(doc)
    else:
        _print(doc)


COMMANDS = (suggest_cmd,)
