"""The export itself: the format's writer over the chosen samples, into a staged folder that is
renamed into place when complete (:func:`export`)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from typing import Any

from gkdata.export.writer import (
    REPORT_FILE,
    STAGE_MARK,
    ExportOptions,
    FormatWriter,
    check_options,
    clear_stale_stages,
    make_report,
    new_stage,
    publish,
    select_keys,
    write_all,
)

__all__ = ["export"]


def _make_writer(fmt: str, size: int | None) -> FormatWriter:
    if fmt == "jacquard":
        from gkdata.export.jacquard import JacquardWriter

        return JacquardWriter()
    if fmt == "cornell":
        from gkdata.export.cornell import CornellWriter

        return CornellWriter(size)
    if fmt == "gknet-cornell":
        from gkdata.export.gknet_cornell import GknetCornellWriter

        return GknetCornellWriter()
    from gkdata.export.gknet_coco import GknetCocoWriter

    return GknetCocoWriter()


def export(opts: ExportOptions, *, progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Write the samples of a store as a dataset folder another program reads (see the package
    docstring for the formats); returns the report (``schemas/export-report.schema.json``), which
    is also written as ``DIR/gkdata-export.json``.

    The folder is written into a hidden sibling (``.DIR.partial-HOST-PID-XXXX``) and renamed to
    ``DIR`` when complete: a failed or interrupted export leaves no folder that looks whole, and
    the stage of a killed one is removed by the next export to ``DIR`` (a report note says so;
    :func:`~gkdata.export.writer.clear_stale_stages`). Raises
    ExportError (and the StoreError of an unreadable store)."""
    from gkdata.outputs import dumps
    from gkdata.store import open_store
    from gkdata.store.shard import fsync_path

    t0 = time.perf_counter()
    out = check_options(opts)
    store = open_store(opts.store)
    try:
        chosen = select_keys(store, opts)
        writer = _make_writer(opts.fmt, opts.size)
        for key, obj, split in chosen:
            writer.check(key, obj, split)
        stale = clear_stale_stages(out)
        stage = new_stage(out)
        try:
            files = write_all(writer, store, chosen, stage, opts, progress)
            finished = writer.finish(stage, store)
            report = make_report(
                opts, store, chosen, stage, files + finished, writer, time.perf_counter() - t0
            )
            report["notes"] = stale + report["notes"]
            (stage / REPORT_FILE).write_text(dumps(report, indent=1) + "\n")
            for path in [*finished, stage / REPORT_FILE]:
                fsync_path(path)
            (stage / STAGE_MARK).unlink()  # a kill from here on leaves a stage no export removes
            publish(stage, out, overwrite=opts.overwrite)
        except BaseException:
            shutil.rmtree(stage, ignore_errors=True)
            raise
    finally:
        store.close()
    return report
