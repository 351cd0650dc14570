"""Ingest a dataset tree into a store: discover -> read -> shards -> store.

The pipeline step between :mod:`gkdata.readers` and :mod:`gkdata.store`: it sits beside the
readers, not inside the store package, so that the store never imports a reader. Crash safety,
who writes what and the resume are described in :mod:`gkdata.ingest.driver`.

The package::

    driver      ingest(): the job folder and its resume, the shards read in this process or in
                worker processes, the assembler process fed or polled, the report
    options     IngestOptions, the job record a resume must match, IngestError / StrictError,
                the report's problem records
    job         the job folder: its lock, the job record a resume must match, the output check,
                what a killed run left
    worker      one shard read (and written and committed without the assembler process)
"""

from __future__ import annotations

from gkdata.ingest.driver import ingest
from gkdata.ingest.job import check_output
from gkdata.ingest.options import (
    DROP_KINDS,
    JOB_VERSION,
    IngestError,
    IngestOptions,
    StrictError,
    options_dict,
    problem_action,
    problem_records,
)

__all__ = [
    "IngestOptions",
    "IngestError",
    "StrictError",
    "ingest",
    "check_output",
    "options_dict",
    "DROP_KINDS",
    "JOB_VERSION",
    "problem_action",
    "problem_records",
]
