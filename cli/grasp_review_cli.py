"""``gkdata review STORE --grasps``: the per-grasp review's prompts, listing, CSV apply and the
per-grasp part of ``--stats`` (the options are ``review``'s, in :mod:`gkcli.curate_cli`; this
module parses answers, calls :mod:`gkdata.curation.grasp_review` / ``grasp_session`` and prints).

Exit codes as ``review``: 0; 1 ``--apply`` with bad lines or held rows; 2 usage (nothing stored
to review: the message says what to run); 3 an input or output that cannot be used.
"""

from __future__ import annotations

import sys
from typing import Any, NoReturn

import click

EXIT_OK, EXIT_CHECK, EXIT_USAGE, EXIT_IO = 0, 1, 2, 3

__all__ = ["review_grasps", "print_stats"]


def _fail(message: str, code: int) -> NoReturn:
    click.echo(f"gkdata: error: {message}", err=True)
    sys.exit(code)


def _prompt_reason(item: Any, what: str) -> str | None:
    """A drop's (or reject's) reason: a number of the menu (the grasp's findings first, then the
    paper's four kinds for an image) or free text; None (cancelled) for q, empty or Ctrl-D."""
    from gkdata.curation import MAX_REASON, REASONS, check_text

    menu = list(item.findings) if item is not None else list(REASONS)
    shown = ", ".join(f"{i + 1} {r}" for i, r in enumerate(menu))
    while True:
        try:
            raw = click.prompt(
                f"  {what} reason ({shown + ', ' if shown else ''}or free text; q or empty: cancel)",
                default="",
                show_default=False,
            )
        except click.Abort:
            click.echo("")
            return None
        t = raw.strip()
        if t.lower() in ("", "q", "quit"):
            return None
        if t.isdigit() and 1 <= int(t) <= len(menu):
            return menu[int(t) - 1]
        try:
            return check_text(t, "reason", MAX_REASON)
        except ValueError as exc:
            click.echo(f"  {exc}")


def _ask(item: Any, image: Any, position: int, total: int) -> tuple[str, str | None]:
    """The answer on one grasp; Ctrl-D at the action prompt quits."""
    from gkdata.curation.grasp_session import parse_grasp_action

    choices = (
        "[a]dd, [d]rop, [s]kip" if item.kind == "suggestion" else "[k]eep, [d]rop, [s]kip"
    ) + ", [u]ndo, [r]eject image, [n]ext image, [q]uit"
    try:
        while True:
            raw = click.prompt(choices, default="", show_default=False)
            action = parse_grasp_action(raw)
            if action is None:
                click.echo(f"  {raw!r}? type one of the letters in brackets")
                continue
            if action in ("drop", "reject"):
                reason = _prompt_reason(item if action == "drop" else None, action)
                if not reason:
                    click.echo(f"  {action} cancelled")
                    continue
                return action, reason
            return action, None
    except click.Abort:
        click.echo("")
        return "quit", None


def _print_json(obj: Any) -> None:
    from gkdata.curation import report_json

    click.echo(report_json(obj))


def _say(line: str, err: bool) -> None:
    click.echo(line, err=err)


def review_grasps(
    store: str,
    *,
    name: str,
    rules: tuple[str, ...],
    suggestions: bool,
    overlap: float,
    list_queue: bool,
    apply_csv_path: str | None,
    as_json: bool,
    **viewer: Any,
) -> None:
    """``review --grasps``: the listing, the CSV apply, or a session."""
    from gkdata.curation import CurationError, JournalError, JournalWriter
    from gkdata.curation.grasp_review import (
        GraspReviewUsageError,
        apply_grasp_csv,
        grasp_queue,
        grasp_queue_listing,
        load_grasp_review,
    )
    from gkdata.curation.grasp_session import run_grasp_review

    if apply_csv_path:
        try:
            r = apply_grasp_csv(store, apply_csv_path, name, suggestions=suggestions)
        except GraspReviewUsageError as exc:
            _fail(str(exc), EXIT_USAGE)
        except CurationError as exc:
            _fail(str(exc), EXIT_IO)
        print_apply_result(store, apply_csv_path, r, as_json, decision="grasp decision")
        sys.exit(EXIT_CHECK if r.bad or r.held else EXIT_OK)
    try:
        review = load_grasp_review(store, rules=rules, suggestions=suggestions)
    except GraspReviewUsageError as exc:
        _fail(str(exc), EXIT_USAGE)
    except CurationError as exc:
        _fail(str(exc), EXIT_IO)
    if review.state.truncated:
        click.echo(f"gkdata: warning: {review.state.truncated}", err=True)
    queue = grasp_queue(review, name, overlap=overlap)
    if list_queue:
        listing = grasp_queue_listing(queue, store)
        if as_json:
            _print_json(listing)
            return
        import textwrap

        click.echo(f"grasps to review in {store}: {_count(len(queue), 'image')}")
        click.echo(textwrap.fill(f"order: {listing['order']}", 78, subsequent_indent="  "))
        for row in listing["queue"]:
            click.echo(
                f"{row['position']:4d}  {row['key']}  {row['flagged']} flagged, {row['unsupported']} unsupported, "
                f"{row['suggestions']} suggested"
            )
        return
    if not queue:
        click.echo(f"{store}: no grasps left to review")
        return
    try:
        writer = JournalWriter(store, reviewer=name)
    except JournalError as exc:
        _fail(str(exc), EXIT_IO)
    try:
        run_grasp_review(store, writer, review, queue, ask=_ask, say=_say, overlap=overlap, **viewer)
    except (CurationError, JournalError) as exc:
        _fail(str(exc), EXIT_IO)
    except OSError as exc:
        _fail(f"{store}: could not record a decision in its journal ({exc.strerror or exc})", EXIT_IO)
    finally:
        writer.close()


def print_grasp_stats(g: dict[str, Any]) -> None:
    """The per-grasp part of ``review --stats`` (nothing when no grasp was decided)."""
    if not g["reviewers"]:
        return

    def share(x: float | None) -> str:
        return "-" if x is None else f"{x:.3f}"

    click.echo("per-grasp review:")
    for r in g["reviewers"]:
        click.echo(
            f"  {r['reviewer']}: kept {r['kept']}, dropped {r['dropped']}, added {r['added']}, "
            f"skipped {r['skipped']}, undone {r['undone']}, from CSV {r['applied']}"
        )
    o = g["overlap"]
    click.echo(
        f"  grasps seen by two or more: {o['grasps']}; agreement {share(o['agreement'])}, "
        f"Cohen's kappa {share(o['kappa'])}"
    )
    for pr in o["pairs"]:
        click.echo(
            f"    {pr['reviewers'][0]} / {pr['reviewers'][1]}: {_count(pr['grasps'], 'grasp')}, agreement "
            f"{share(pr['agreement'])}, kappa {share(pr['kappa'])}"
        )
    click.echo(f"  grasp conflicts: {len(g['conflicts'])} ({g['open_conflicts']} open)")
    for c in g["conflicts"]:
        votes = ", ".join(f"{k} {v}" for k, v in c["votes"].items())
        state = f"settled: {c['decision']}" if c["settled"] else "open: pending until a further vote"
        click.echo(f"    {c['key']} {c['grasp_id']}: {votes} ({state})")


def _count(n: int, noun: str) -> str:
    """``1 decision``, ``2 decisions``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _share(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def print_stats(s: dict[str, Any]) -> None:
    """What ``review --stats`` prints: per reviewer, the overlap and conflicts, then the per-grasp part."""
    from rich.console import Console
    from rich.table import Table
    from rich.text import Text

    console = Console()
    t = Table(title=Text(f"review of {s['store']} ({_count(s['entries'], 'journal line')})"))
    for col in ("reviewer", "decided", "kept", "rejected", "skipped", "undone", "from CSV", "images / min"):
        t.add_column(col)
    for r in s["reviewers"]:
        rate = "-" if r["images_per_minute"] is None else f"{r['images_per_minute']:.1f}"
        t.add_row(
            r["reviewer"],
            *(str(r[k]) for k in ("decided", "kept", "rejected", "skipped", "undone", "applied")),
            rate,
        )
    console.print(t)
    applied = sum(r["applied"] for r in s["reviewers"])
    if applied:
        console.print(
            f"applied from CSV: {_count(applied, 'decision')} (review --apply); counted in decided, left out of images / min",
            markup=False,
            highlight=False,
        )
    o = s["overlap"]
    console.print(
        f"overlap: {_count(o['images'], 'image')} seen by two or more; agreement {_share(o['agreement'])}, "
        f"Cohen's kappa {_share(o['kappa'])}",
        markup=False,
        highlight=False,
    )
    for pr in o["pairs"]:
        console.print(
            f"  {pr['reviewers'][0]} / {pr['reviewers'][1]}: {_count(pr['images'], 'image')}, agreement "
            f"{_share(pr['agreement'])}, kappa {_share(pr['kappa'])}",
            markup=False,
            highlight=False,
        )
    console.print(f"conflicts: {len(s['conflicts'])} ({s['open_conflicts']} open)", markup=False)
    for c in s["conflicts"]:
        votes = ", ".join(f"{k} {v}" for k, v in c["votes"].items())
        state = f"settled: {c['decision']}" if c["settled"] else "open: pending until a further vote"
        console.print(f"  {c['key']}: {votes} ({state})", markup=False, highlight=False)
    console.print(f"rule: {s['rule']}", markup=False, highlight=False)
    if s.get("grasps"):
        print_grasp_stats(s["grasps"])


def print_apply_result(
    store: str, csv_path: str, r: Any, as_json: bool, *, decision: str, held: str | None = None
) -> None:
    """What ``review --apply`` (per image or per grasp) prints: each bad or held line on stderr,
    then the counts (``--json``: the store, the CSV, ``recorded``, ``bad_lines``, ``held_lines``).
    ``decision`` names what was recorded; ``held``, when given, what was held."""
    for line in r.bad + r.held:
        click.echo(f"gkdata: {line}", err=True)
    if as_json:
        _print_json(
            {
                "store": store,
                "csv": csv_path,
                "recorded": r.recorded,
                "bad_lines": r.bad,
                "held_lines": r.held,
            }
        )
        return
    n_held = _count(len(r.held), held) if held else str(len(r.held))
    click.echo(
        f"{csv_path}: {_count(r.recorded, decision)} recorded"
        + (f", {_count(len(r.bad), 'bad line')} skipped" if r.bad else "")
        + (f", {n_held} held by another reviewer's session left out (apply again later)" if r.held else "")
    )
