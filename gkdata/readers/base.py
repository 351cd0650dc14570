"""What a dataset reader is (:class:`DatasetReader`) and how it reads one sample's files with
their provenance (:class:`SampleFiles`); the Cornell and Jacquard readers build on both.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import Any

import numpy as np

from gkdata.readers.common import (
    SampleError,
    SampleRef,
    SourceTree,
    decode_image,
    decode_text,
    file_record,
    read_source,
)
from gkdata.sample import Problem, Sample, SourceFile

__all__ = ["DatasetReader", "SampleFiles"]


class SampleFiles:
    """One sample's files while its reader reads them.

    Every file read through it is recorded (role, path, sha256, size: the sample's ``files``);
    ``problems`` collects what decoding found (non-UTF-8 text, decoder warnings). A file that
    cannot be read or decoded raises SampleError for the sample (:func:`read_source`,
    :func:`decode_image`).
    """

    def __init__(self, tree: SourceTree, ref: SampleRef):
        self.tree = tree
        self.key = ref.key
        self.paths = ref.files
        self.extra = ref.extra
        self.records: list[SourceFile] = []
        self.problems: list[Problem] = []

    def require(self, role: str, message: str, *, at: str | None = None) -> None:
        """Raise SampleError (``missing_file``, ``message``) when the sample has no ``role`` file;
        the problem names ``at`` (default: the sample's first file)."""
        if role not in self.paths:
            where = at if at is not None else next(iter(self.paths.values()))
            raise SampleError(Problem("missing_file", where, message, "error", key=self.key))

    def read(self, role: str) -> bytes:
        """The bytes of the ``role`` file, recorded."""
        path = self.paths[role]
        data = read_source(self.tree, path, self.key)
        self.records.append(file_record(role, path, data))
        return data

    def image(self, role: str, mode: str) -> np.ndarray:
        """The ``role`` file decoded by :func:`decode_image` in ``mode``."""
        return decode_image(
            self.read(role), file=self.paths[role], key=self.key, mode=mode, problems=self.problems
        )

    def text(self, role: str) -> str:
        """The ``role`` file as text (:func:`decode_text`)."""
        return decode_text(self.read(role), file=self.paths[role], key=self.key, problems=self.problems)

    def sample(self, source: str, **parts: Any) -> Sample:
        """The :class:`~gkdata.sample.Sample` read from these files: its key, object id (from the
        reference), provenance and problems from here, its arrays (and the like) in ``parts``."""
        return Sample(
            key=self.key,
            source=source,
            object_id=self.extra.get("object_id"),
            files=self.records,
            problems=self.problems,
            **parts,
        )


class DatasetReader(ABC):
    """What every dataset reader is: a :class:`SourceTree` (``tree``), a ``source`` name,
    ``discover()`` -> (sample references sorted by key, problems found while listing) and
    ``read(ref)`` -> one :class:`~gkdata.sample.Sample` (SampleError when it cannot be ingested).
    Iterating a reader reads every discovered sample in key order."""

    source: str
    tree: SourceTree

    @abstractmethod
    def discover(self) -> tuple[list[SampleRef], list[Problem]]:
        """The sample references, sorted by key, and the problems found while listing."""

    @abstractmethod
    def read(self, ref: SampleRef) -> Sample:
        """One sample (SampleError when it cannot be ingested)."""

    def __iter__(self) -> Iterator[Sample]:
        refs, _ = self.discover()
        for ref in refs:
            yield self.read(ref)
