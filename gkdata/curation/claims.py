"""Claims on images: which reviewer is looking at which image, so that several reviewers on one
queue are never shown the same image at once, and an image a reviewer holds returns to the queue
the moment that reviewer's process ends, however it ends.

The choice: one lock file per claimed image, ``<store>.review.claims/<sha1(key)[:24]>.claim``,
held with an exclusive non-blocking ``flock``. The kernel drops a ``flock`` when the process that
holds it exits, is killed (SIGKILL included) or its machine reboots, so a claim needs no
heartbeat, no clock and no clean-up pass: a dead reviewer's image is free at once. (A claims
journal with pid + host + heartbeat would need a timeout before taking a claim over, during which
the image is lost to the queue, and a clock shared by every host.) ``flock`` is per open file
description, so two sessions inside one process (tests, a program driving
:func:`gkdata.curation.review.run_review` twice) exclude each other as two processes do. The file
holds the holder's reviewer name, pid, host and start time, for people looking at the folder.

A claim is released by unlinking its file while still holding the lock, then closing it. Taking a
claim checks, after locking, that the path still names the file locked (``fstat`` against
``stat``): a claimer that opened the file just before its holder unlinked it would otherwise hold
a lock on a file nobody else sees. The folder therefore holds only the claims held now (and those
of processes killed while holding one, unlocked, taken over by the next claimer).

The claims folder and every file in it are opened with
:func:`gkdata.inputs.open_companion` (through :func:`~gkdata.curation.journal.companion_dir` and
:func:`~gkdata.curation.journal.open_companion_file`): a claim file or folder that is a symbolic
link is refused with one line naming it, and the link's target is never written.

On NFS, Linux emulates ``flock`` with POSIX locks through the lock manager: claims then work
across hosts as long as the lock manager runs (``nolock`` mounts would make every claim succeed).

Which images go to two reviewers (``--overlap F``, :func:`in_overlap`) is a pure function of the
key and F, the same in every process that is given the same F.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
from pathlib import Path

from .journal import JournalError, companion_dir, host_name, open_companion_file, read_holder, utc_now

__all__ = ["claims_dir", "claim_path", "Claim", "try_claim", "claim_holder", "in_overlap", "overlap_share"]


def claims_dir(store_path: str | os.PathLike[str]) -> Path:
    """``<store>.review.claims``: the folder of the claim files (and the reviewers' name locks)."""
    p = Path(store_path)
    return p.with_name(p.name + ".review.claims")


def claim_path(store_path: str | os.PathLike[str], key: str) -> Path:
    """The claim file of image ``key``."""
    return claims_dir(store_path) / (hashlib.sha1(key.encode("utf-8")).hexdigest()[:24] + ".claim")


class Claim:
    """A held claim on one image; :meth:`release` (or closing the process) gives it back."""

    def __init__(self, path: Path, fd: int, key: str):
        self.path = path
        self.key = key
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Give the image back: the file unlinked while still locked, then closed."""
        if self._fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        finally:
            os.close(self._fd)  # closing the last descriptor drops the flock
            self._fd = None

    def __enter__(self) -> Claim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def try_claim(store_path: str | os.PathLike[str], key: str, reviewer: str) -> Claim | None:
    """Claim image ``key`` for ``reviewer``; None when another session holds it.

    Raises:
        JournalError: the claims folder cannot be used (permissions, a full disk).
    """
    path = claim_path(store_path, key)
    for _ in range(16):  # a claim file unlinked under us is retried; 16 races in a row do not happen
        companion_dir(path.parent)
        fd = open_companion_file(path, os.O_RDWR | os.O_CREAT, "claim file")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return None
            raise JournalError(f"{path}: cannot lock the claim file ({exc.strerror or exc})") from None
        try:
            same = os.fstat(fd).st_ino == os.lstat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # its holder released it (unlinked) between our open and our lock: again
            os.close(fd)
            continue
        info = {"key": key, "reviewer": reviewer, "pid": os.getpid(), "host": host_name(), "since": utc_now()}
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode("utf-8"), 0)
        except OSError:
            pass  # the lock is the claim; the text is for people
        return Claim(path, fd, key)
    raise JournalError(f"{path}: the claim file kept being replaced; is another program removing it?")


def claim_holder(store_path: str | os.PathLike[str], key: str) -> str:
    """`` (REVIEWER, pid P on HOST, since TIME)`` of the session holding image ``key`` as its claim file
    says, or ``""`` when the file is gone or says nothing readable (never read through a link)."""
    try:
        fd = open_companion_file(claim_path(store_path, key), os.O_RDONLY, "claim file")
    except (FileNotFoundError, JournalError):
        return ""
    try:
        return read_holder(fd, with_name=True)
    finally:
        os.close(fd)


def overlap_share(key: str) -> float:
    """A number in [0, 1) drawn from the key alone (SHA-256): the same in every process."""
    return int.from_bytes(hashlib.sha256(key.encode("utf-8")).digest()[:8], "big") / 2.0**64


def in_overlap(key: str, overlap: float) -> bool:
    """Is image ``key`` among the share ``overlap`` of images shown to two reviewers? A larger
    share contains every image of a smaller one."""
    return overlap_share(key) < overlap
