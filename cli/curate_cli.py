"""``gkdata build-ajd`` and ``gkdata review``: curation of Jacquard into the AJD (gkdata.curation).

The commands are click command objects, registered on the ``gkdata`` group by
``cli.add_command`` for each of :data:`COMMANDS`.

Exit codes as ``gkdata``: 0 success; 1 data failed a check (``review --apply`` with bad lines, or
rows left out because another reviewer held their image); 2 usage error; 3 an input or output
could not be used (unreadable store or journal, a companion file or folder that is a symbolic link
or not a regular file, somebody else reviewing the store, an output that is not an AJD store).
"""

from __future__ import annotations

import sys
from typing import Any, NoReturn

import click

from .common import guard_folder, guard_outputs, with_progress

EXIT_OK, EXIT_CHECK, EXIT_USAGE, EXIT_IO = 0, 1, 2, 3

__all__ = ["build_ajd", "review", "COMMANDS"]


def _fail(message: str, code: int) -> NoReturn:
    click.echo(f"gkdata: error: {message}", err=True)
    sys.exit(code)


def _print_json(obj: Any) -> None:
    from gkdata.curation import report_json

    click.echo(report_json(obj))


def _histogram_lines(hist: dict[str, list[Any]], width: int = 40) -> list[str]:
    counts = hist["counts"]
    edges = hist["edges"]
    top = max(counts, default=0) or 1
    out = []
    for i, c in enumerate(counts):
        bar = "#" * int(round(width * c / top))
        close = "]" if i == len(counts) - 1 else ")"
        out.append(f"[{edges[i]:.1f}, {edges[i + 1]:.1f}{close} {c:6d} {bar}")
    return out


def _print_build_report(r: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    g = r["grasps"]
    pi = g["per_image_in_output"]
    t = Table(title=Text(f"build-ajd {r['source']} -> {r['output']}"), show_header=False)
    rows = [
        ("images", str(r["samples"])),
        ("kept", str(r["kept"])),
        ("dropped", str(r["dropped"])),
        *[(f"  {k}", str(v)) for k, v in r["dropped_by_reason"].items()],
        ("pending", f"{r['pending']} ({'included' if r['params']['pending'] == 'include' else 'excluded'})"),
        ("images in the AJD store", f"{r['in_output']} ({r['resized']} resized, {r['copied']} copied)"),
        ("decided by", ", ".join(f"{k} {v}" for k, v in r["decided_by"].items())),
        ("grasps in the AJD store", f"{g['in_output']} of {g['total']} ({100 * g['share_in_output']:.1f} %)"),
        ("grasps per image (AJD)", f"min {pi['min']}, mean {pi['mean']:.1f}, max {pi['max']}"),
        (
            "ratios",
            "from the cache"
            if r["ratios"]["cached"]
            else f"computed in {r['ratios']['seconds']:.1f} s and cached",
        ),
        (
            "thresholds",
            f"keep > {r['params']['keep_above']}, drop < {r['params']['drop_below']}; size {r['params']['size']}",
        ),
        ("written", "yes" if r["written"] else "no, already up to date"),
        ("time", f"{r['seconds']:.1f} s"),
    ]
    if r["journal"]["truncated"]:
        rows.append(("journal", r["journal"]["truncated"]))
    for a, b in rows:
        t.add_row(Text(a), Text(b))  # paths and reasons as text, never as rich markup
    console = Console()
    console.print(t)
    console.print("ratio histogram (images with a ratio):", markup=False)
    for line in _histogram_lines(r["ratio_histogram"]):
        console.print("  " + line, markup=False, highlight=False)


@click.command("build-ajd")
@click.argument("jacquard_store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "-o",
    "--out",
    "out",
    required=True,
    type=click.Path(dir_okay=False, path_type=str),
    help="AJD store to write (HDF5). An existing AJD store there is brought up to date: unchanged "
    "samples are copied, only new ones resized. OUT changes only when the new store is complete: an interrupted run leaves it as it was.",
)
@click.option(
    "--keep-above",
    default=0.8,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Rule: keep an image whose ratio (union of grasp rectangles AND mask / mask) is larger.",
)
@click.option(
    "--drop-below",
    default=0.2,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Rule: drop an image whose ratio is smaller. Between the two: pending (for review).",
)
@click.option(
    "--size",
    default=512,
    show_default=True,
    type=click.IntRange(16, 8192),
    help="Side of the square AJD images; image, depths, mask and grasps go through one letterbox affine.",
)
@click.option(
    "--pending",
    default="exclude",
    show_default=True,
    type=click.Choice(["exclude", "include"]),
    help="Leave images still pending review out of the AJD store, or put them in.",
)
@click.option(
    "--report",
    "report_csv",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="Also write a CSV: key,ratio,grasps,decision,origin (decision keep/drop/pending; origin rule or a reviewer).",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the report as one JSON object (schemas/ajd-report.schema.json).",
)
def build_ajd(
    jacquard_store: str,
    out: str,
    keep_above: float,
    drop_below: float,
    size: int,
    pending: str,
    report_csv: str | None,
    as_json: bool,
) -> None:
    """Build the Abridged Jacquard Dataset from JACQUARD_STORE, as in the GKNet paper.

    The ratio of each image (covered share of the object mask) is computed once and cached in
    JACQUARD_STORE (/derived/curation_ratios). Rules: keep above --keep-above, drop below
    --drop-below, pending between; reviewers' decisions (gkdata review, in
    JACQUARD_STORE.review.jsonl) override the rules. Images without a mask or grasps are dropped.
    With several reviewers the majority of their votes decides; a tie is pending (held out unless
    --pending include) until a further reviewer's vote settles it. The AJD store records who
    decided: each sample's origin (the reviewers whose votes won) and every image's votes in
    /derived/curation.
    """
    from gkdata.curation import CurationError, CurationParams, decisions_csv
    from gkdata.curation import build_ajd as run_build
    from gkdata.outputs import atomic_write
    from gkdata.store import StoreError

    try:
        params = CurationParams(keep_above=keep_above, drop_below=drop_below, size=size, pending=pending)
    except ValueError as exc:
        _fail(str(exc), EXIT_USAGE)
    guard_outputs(
        "gkdata",
        [("-o", out), ("--report", report_csv)],
        [("the source store", jacquard_store)],
        stores=[jacquard_store, out],
    )
    guard_folder("gkdata", "--report", report_csv)
    try:
        report, decisions = with_progress(
            lambda cb: run_build(jacquard_store, out, params, progress=cb), quiet=as_json
        )
    except (CurationError, StoreError) as exc:
        _fail(str(exc), EXIT_IO)
    except OSError as exc:  # a full disk: the stores are left as they were (every write is atomic)
        _fail(f"{out}: could not write the AJD store ({exc.strerror or exc})", EXIT_IO)
    if report_csv is not None:
        try:
            atomic_write(report_csv, decisions_csv(decisions))
        except OSError as exc:
            _fail(f"{report_csv}: cannot write the report ({exc.strerror or exc})", EXIT_IO)
    if as_json:
        _print_json(report)
    else:
        _print_build_report(report)


# --------------------------------------------------------------------------------------------
# review
# --------------------------------------------------------------------------------------------


def _prompt_action() -> str:
    from gkdata.curation import parse_action

    while True:
        raw = click.prompt("[k]eep, [r]eject, [s]kip, [u]ndo, [q]uit", default="", show_default=False)
        action = parse_action(raw)
        if action is not None:
            return action
        click.echo(f"  {raw!r}? type k, r, s, u or q")


def _prompt_reason() -> str | None:
    """The reject's reason; None (the reject cancelled) for q, an empty answer or Ctrl-D."""
    from gkdata.curation import MAX_REASON, REASONS, check_text, parse_reason

    menu = ", ".join(f"{i + 1} {r}" for i, r in enumerate(REASONS))
    while True:
        try:
            raw = click.prompt(
                f"  reason ({menu}, or free text; q or empty: cancel the reject)",
                default="",
                show_default=False,
            )
        except click.Abort:
            click.echo("")
            return None
        if raw.strip().lower() in ("", "q", "quit"):
            return None
        try:  # an arrow key's escape sequence, a pasted tab
            return check_text(parse_reason(raw), "reason", MAX_REASON)
        except ValueError as exc:
            click.echo(f"  {exc}")


def _ask(d: Any, position: int, total: int) -> tuple[str, str | None]:
    """The reviewer's answer at the prompt; end of input (Ctrl-D) at the action prompt quits, at
    the reason prompt (like q or an empty answer) cancels the reject and asks for the action again."""
    try:
        while True:
            action = _prompt_action()
            if action != "reject":
                return action, None
            reason = _prompt_reason()
            if reason:
                return action, reason
            click.echo("  reject cancelled")
    except click.Abort:
        click.echo("")
        return "quit", None


def _say(line: str, err: bool) -> None:
    click.echo(line, err=err)


def _print_queue(queue: list[Any], store: str) -> None:
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    t = Table(title=Text(f"pending review: {store} ({len(queue)})"))
    for col in ("#", "key", "ratio", "grasps", "status"):
        t.add_column(col)
    for i, d in enumerate(queue):
        t.add_row(
            str(i + 1),
            Text(d.key),
            f"{d.ratio:.3f}",
            str(d.grasps),
            "skipped" if d.reviewed == "skip" else "new",
        )
    Console().print(t)


@click.command("review")
@click.argument("jacquard_store", type=click.Path(exists=True, dir_okay=False, path_type=str))
@click.option(
    "--viewer",
    default="spawn",
    show_default=True,
    type=click.Choice(["spawn", "web", "save"]),
    help="Where the images go: a native rerun viewer (needs a display), the web viewer served on "
    "127.0.0.1 only, or save to an .rrd file (headless; see --rrd).",
)
@click.option(
    "--rrd",
    default=None,
    type=click.Path(dir_okay=False, path_type=str),
    help="The .rrd file of --viewer save (default: JACQUARD_STORE.review.rrd).",
)
@click.option(
    "--web-port",
    default=9090,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Web viewer port (--viewer web).",
)
@click.option(
    "--grpc-port",
    default=9876,
    show_default=True,
    type=click.IntRange(1, 65535),
    help="Port of the data server behind the web viewer (--viewer web).",
)
@click.option(
    "--order",
    default="ratio",
    show_default=True,
    type=click.Choice(["ratio", "key"]),
    help="Queue order: lowest ratio first, or by key. Skipped images come after the rest.",
)
@click.option(
    "--reviewer",
    default=None,
    help="Your name in the journal (default: the login name). One process per name at a time; "
    "other names review the same store beside you.",
)
@click.option(
    "--keep-above",
    default=0.8,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="The rule band to review is drop-below .. keep-above (use build-ajd's values).",
)
@click.option(
    "--drop-below", default=0.2, show_default=True, type=click.FloatRange(0, 1), help="See --keep-above."
)
@click.option(
    "--apply",
    "apply_csv_path",
    default=None,
    type=click.Path(exists=True, dir_okay=False, path_type=str),
    help="Record the decisions of a CSV (header key,decision,reason,reviewer; decision keep or reject) "
    "without any UI. Bad lines are reported with their line number and skipped (exit 1); a key on two rows "
    "records neither. Refused (exit 3) while a reviewer the CSV names runs a review of the store; a row "
    "whose image another reviewer is looking at is left out and reported (exit 1). At most 64 MB.",
)
@click.option(
    "--overlap",
    default=0.0,
    show_default=True,
    type=click.FloatRange(0, 1),
    help="Share of the images shown to two reviewers (for --stats' agreement): chosen per image from "
    "its key alone, so every reviewer must be given the same value.",
)
@click.option(
    "--grasps",
    is_flag=True,
    help="Review single grasps: the images with findings of 'gkdata check-grasps' (or, with --suggestions, "
    "model suggestions), most flagged grasps first, then most annotations no suggestion supports, then most "
    "suggestions, then by key. Per grasp: keep, drop (a reason: a rule's name or free text), add (accept a "
    "suggestion), skip, undo; r rejects the whole image. --apply then reads key,grasp_id,decision,reason,reviewer.",
)
@click.option(
    "--rule",
    "rules",
    multiple=True,
    help="With --grasps: only these rules' findings (repeatable; default all).",
)
@click.option(
    "--suggestions",
    is_flag=True,
    help="With --grasps: also the model's suggestions stored by 'gknet suggest'.",
)
@click.option("--list", "list_queue", is_flag=True, help="Print the pending queue and exit.")
@click.option(
    "--stats",
    is_flag=True,
    help="Print the team's numbers and exit: per reviewer decided / kept / rejected and images per "
    "minute (decisions applied from a CSV are counted apart and are no pace), agreement on the images two "
    "reviewers saw (raw and Cohen's kappa), the conflicting images.",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="With --list, --apply or --stats: print JSON (--stats: schemas/review-stats.schema.json).",
)
def review(
    jacquard_store: str,
    viewer: str,
    rrd: str | None,
    web_port: int,
    grpc_port: int,
    order: str,
    reviewer: str | None,
    keep_above: float,
    drop_below: float,
    apply_csv_path: str | None,
    overlap: float,
    list_queue: bool,
    stats: bool,
    as_json: bool,
    grasps: bool = False,
    rules: tuple[str, ...] = (),
    suggestions: bool = False,
) -> None:
    """Review the images whose ratio is between the thresholds (0.2 .. 0.8 by default), one at a time.

    Each pending image goes to rerun (RGB, mask, grasp rectangles, covered / uncovered parts of
    the object, a text panel) under review/<key>/; then type keep, reject (and a reason: one_sided,
    implausible, sparse, orientation_dependent or free text; q or an empty reason cancels the
    reject), skip, undo or quit. Every decision is
    written to JACQUARD_STORE.review.jsonl at once (kept even if the machine stops), so a later review continues where
    this one stopped, and 'gkdata build-ajd' applies them.

    A team reviews one store at once: each runs 'gkdata review STORE --reviewer NAME' (one
    process per name; a second one with the same name is refused). Each is shown the next image
    nobody else holds; the claim lapses when its holder quits or dies (even kill -9), and the image
    goes back to the queue. When all that is left is held by others, the session waits for it
    (Ctrl-C stops). Conflicts: the majority of the reviewers' votes decides; a tie (one
    keep, one reject) is held out of the AJD as pending, and shown to a further reviewer, whose
    vote settles it. build-ajd records who decided each image.
    """
    from gkdata.curation import CurationError, ReviewUsageError, check_reviewer, default_reviewer, load_review

    if sum(map(bool, (apply_csv_path, list_queue, stats))) > 1:
        _fail("give one of --apply, --list and --stats", EXIT_USAGE)
    if stats:
        _review_stats(jacquard_store, as_json)
        return
    guard_outputs(
        "gkdata",
        [("--rrd", rrd if viewer == "save" else None)],
        [("the store", jacquard_store), ("the --apply file", apply_csv_path)],
        stores=[jacquard_store],
    )
    try:
        name = check_reviewer(reviewer if reviewer is not None else default_reviewer())
    except ValueError as exc:
        _fail(str(exc), EXIT_USAGE)
    if (rules or suggestions) and not grasps:
        _fail("--rule and --suggestions go with --grasps", EXIT_USAGE)
    if grasps:
        from .grasp_review_cli import review_grasps

        view = {"viewer": viewer, "rrd": rrd, "web_port": web_port, "grpc_port": grpc_port}
        opts = {"list_queue": list_queue, "apply_csv_path": apply_csv_path, "as_json": as_json}
        review_grasps(
            jacquard_store, name=name, rules=rules, suggestions=suggestions, overlap=overlap, **opts, **view
        )
        return
    try:
        decisions, queue, state = load_review(
            jacquard_store,
            order,
            keep_above,
            drop_below,
            reviewer=name if (reviewer is not None or overlap or not list_queue) else None,
            overlap=overlap,
        )
    except ReviewUsageError as exc:
        _fail(str(exc), EXIT_USAGE)
    except CurationError as exc:
        _fail(str(exc), EXIT_IO)
    if state.truncated:
        click.echo(f"gkdata: warning: {state.truncated}", err=True)
    if list_queue:
        _review_list(jacquard_store, queue, as_json)
    elif apply_csv_path:
        _review_apply(jacquard_store, apply_csv_path, name, {d.key for d in decisions}, as_json)
    elif not queue:
        click.echo(f"{jacquard_store}: nothing pending review")
    else:
        _review_session(
            jacquard_store,
            queue,
            name,
            viewer=viewer,
            rrd=rrd,
            web_port=web_port,
            grpc_port=grpc_port,
            overlap=overlap,
        )


def _review_stats(store: str, as_json: bool) -> None:
    from gkdata.curation import JournalError, review_stats

    try:
        s = review_stats(store)
    except JournalError as exc:
        _fail(str(exc), EXIT_IO)
    if as_json:
        _print_json(s)
    else:
        from .grasp_review_cli import print_stats

        print_stats(s)


def _count(n: int, noun: str) -> str:
    """``1 decision``, ``2 decisions``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _review_list(store: str, queue: list[Any], as_json: bool) -> None:
    from gkdata.curation import queue_listing

    if as_json:
        _print_json(queue_listing(queue, store))
    else:
        _print_queue(queue, store)


def _review_apply(store: str, csv_path: str, name: str, known: set[str], as_json: bool) -> None:
    from gkdata.curation import CurationError, ReviewUsageError, apply_csv

    try:
        r = apply_csv(store, csv_path, name, known)
    except ReviewUsageError as exc:
        _fail(str(exc), EXIT_USAGE)
    except CurationError as exc:
        _fail(str(exc), EXIT_IO)
    from .grasp_review_cli import print_apply_result

    print_apply_result(store, csv_path, r, as_json, decision="decision", held="row")
    sys.exit(EXIT_CHECK if r.bad or r.held else EXIT_OK)


def _review_session(store: str, queue: list[Any], name: str, **viewer: Any) -> None:
    from gkdata.curation import CurationError, JournalError, JournalWriter, run_review

    try:
        writer = JournalWriter(store, reviewer=name)
    except JournalError as exc:
        _fail(str(exc), EXIT_IO)
    try:
        run_review(store, writer, queue, ask=_ask, say=_say, **viewer)
    except (CurationError, JournalError) as exc:
        _fail(str(exc), EXIT_IO)
    except OSError as exc:  # a full disk: the decisions recorded before it stay, fsync'd
        _fail(f"{store}: could not record a decision in its journal ({exc.strerror or exc})", EXIT_IO)
    finally:
        writer.close()


COMMANDS = [build_ajd, review]
