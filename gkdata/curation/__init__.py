"""Curation of the Jacquard dataset into the Abridged Jacquard Dataset (AJD), as in the paper.

The paper (section "Jacquard Dataset") selects images by the ratio of the union of all grasp
rectangles to the object's mask: keep an image whose ratio is larger than 0.8, remove it when the
ratio is less than 0.2, and check the rest by hand, removing those whose annotations are
one-sided, implausible, sparse or orientation dependent. This package computes that ratio, makes
the rule decisions, merges the reviewers' decisions (the journal) over them, and writes the AJD
store: the kept images letterboxed to a square size through one affine.

The modules, in the order the work flows (each imports only those above it)::

    grasp_votes  per-grasp votes of the journal (format 1.2): how they settle a grasp
    journal    the reviewers' decisions: append-only, fsync'd JSON lines beside the store
    writer     a reviewer's process appending to the journal, under its name lock
    ratio      the coverage ratio of an image; the ratios of a store, cached in it
    decisions  CurationParams, the rule decisions, reviewers over rules, the review queue
    resize     one letterbox affine for image, depths, mask and grasps (the AJD's square size)
    ajd        build_ajd: the AJD store written incrementally, never half-written; its report
    viewer     the review's pictures in rerun (file, native or web viewer)
    claims     which reviewer holds which image (a flock per image; lapses when the holder dies)
    review     a review session: the reviewer's queue, claims, typed answers, a CSV, undo
    team       --stats: per reviewer numbers, agreement (raw, Cohen's kappa), conflicts
    grasp_review  review --grasps: the images with findings or suggestions, per-grasp CSV, edits

Dependencies: numpy, OpenCV and shapely; rerun inside the functions that log to it.
"""

from __future__ import annotations

from .ajd import REPORT_FORMAT, REPORT_VERSION, build_ajd, decisions_csv, report_json
from .claims import in_overlap, try_claim
from .decisions import (
    PENDING_MODES,
    RULE_DECISIONS,
    CurationError,
    CurationParams,
    Decision,
    decide,
    ratio_histogram,
    review_queue,
    rule_decision,
)
from .journal import (
    DECISIONS,
    JOURNAL_FORMAT,
    JOURNAL_VERSION,
    MAX_KEY,
    MAX_REASON,
    REASONS,
    JournalEntry,
    JournalError,
    JournalLockedError,
    JournalState,
    check_reviewer,
    check_text,
    journal_path,
    lock_path,
    read_journal,
    replay,
    reviewer_lock_path,
    settle,
    utc_now,
)
from .ratio import (
    DROP_REASONS,
    RATIO_PARAMS,
    RatioTable,
    SampleRatio,
    compute_ratios,
    coverage_ratio,
    coverage_ratio_exact,
    grasp_union_mask,
    ratios_for_store,
    sample_ratio,
)
from .resize import RESIZE_VERSION, resize_sample, warp_depth, warp_image, warp_mask
from .review import (
    ApplyResult,
    ReviewSummary,
    ReviewUsageError,
    apply_csv,
    default_reviewer,
    load_review,
    needs_vote,
    parse_action,
    parse_reason,
    queue_listing,
    read_decisions_csv,
    reviewer_queue,
    run_review,
    votes_needed,
)
from .team import CONFLICT_RULE, cohen_kappa, review_stats, stats_of
from .viewer import ReviewViewer, log_review_context, log_review_item, open_review_viewer, review_paths
from .writer import JournalWriter, ReviewerLock

__all__ = [
    # ratio
    "RATIO_PARAMS",
    "DROP_REASONS",
    "RatioTable",
    "SampleRatio",
    "coverage_ratio",
    "coverage_ratio_exact",
    "grasp_union_mask",
    "sample_ratio",
    "compute_ratios",
    "ratios_for_store",
    # decisions
    "RULE_DECISIONS",
    "PENDING_MODES",
    "CurationError",
    "CurationParams",
    "Decision",
    "rule_decision",
    "decide",
    "review_queue",
    "ratio_histogram",
    # resize
    "RESIZE_VERSION",
    "warp_image",
    "warp_depth",
    "warp_mask",
    "resize_sample",
    # ajd
    "REPORT_FORMAT",
    "REPORT_VERSION",
    "build_ajd",
    "decisions_csv",
    "report_json",
    # journal
    "JOURNAL_FORMAT",
    "JOURNAL_VERSION",
    "REASONS",
    "DECISIONS",
    "JournalError",
    "JournalLockedError",
    "JournalEntry",
    "JournalState",
    "JournalWriter",
    "ReviewerLock",
    "journal_path",
    "lock_path",
    "read_journal",
    "replay",
    "check_reviewer",
    "check_text",
    "MAX_KEY",
    "MAX_REASON",
    "utc_now",
    # viewer
    "review_paths",
    "log_review_context",
    "log_review_item",
    "ReviewViewer",
    "open_review_viewer",
    # review
    "ReviewUsageError",
    "ReviewSummary",
    "default_reviewer",
    "load_review",
    "parse_action",
    "parse_reason",
    "read_decisions_csv",
    "apply_csv",
    "ApplyResult",
    "queue_listing",
    "run_review",
    "reviewer_queue",
    "needs_vote",
    "votes_needed",
    # claims
    "try_claim",
    "in_overlap",
    # team
    "CONFLICT_RULE",
    "cohen_kappa",
    "review_stats",
    "stats_of",
    "settle",
    "reviewer_lock_path",
]
