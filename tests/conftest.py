from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def samples_root() -> Path | None:
    """The real samples: $GKDATA_SAMPLES, else ../shared/data beside the repository."""
    env = os.environ.get("GKDATA_SAMPLES")
    p = Path(env) if env else REPO.parent / "shared" / "data"
    return p if (p / "cornell").is_dir() and (p / "jacquard").is_dir() else None


@pytest.fixture(scope="session")
def samples() -> Path:
    root = samples_root()
    if root is None:
        pytest.skip("real samples not found: set GKDATA_SAMPLES or put shared/data beside the repository")
    return root


#: the only reasons a test may skip for: the machine (no CUDA device, or one where the test checks
#: the CPU-only behaviour), the real samples absent ($GKDATA_SAMPLES / ../shared/data), torchvision's
#: optional deform_conv2d not importable beside this torch, and an operating system without a device
#: file or module the test needs. Any other skip (a missing test extra such as hdf5plugin, a
#: mistyped importorskip) fails the run with its reason (``pytest_runtest_makereport`` below).
ALLOWED_SKIPS = (
    r"no CUDA device",
    r"needs CUDA",
    r"this machine has CUDA",
    r"real samples not found: ",
    r"torchvision\.ops\.deform_conv2d does not import",
    r"no /dev/(full|zero) on this system",
    r"needs Linux /proc/net/tcp",
    r"could not import 'fcntl'",
)


def skip_is_allowed(reason: str) -> bool:
    """Whether a skip's reason starts with one of :data:`ALLOWED_SKIPS`."""
    return any(re.match(pattern, reason) for pattern in ALLOWED_SKIPS)


def _skip_reason(longrepr: object) -> str:
    """The reason of a skip report (pytest gives ``(path, line, 'Skipped: reason')``)."""
    text = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
    return text.removeprefix("Skipped: ")


def _fail_disallowed_skip(report: pytest.CollectReport | pytest.TestReport) -> None:
    if not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = _skip_reason(report.longrepr)
    if not skip_is_allowed(reason):
        report.outcome = "failed"
        report.longrepr = (
            f"skipped for a reason not on tests/conftest.py's ALLOWED_SKIPS, so it fails: {reason}\n"
            "(install the test extra, '.[test]' / '.[codecs]', or make the test run here)"
        )


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> pytest.TestReport:
    report = yield
    _fail_disallowed_skip(report)
    return report


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> pytest.CollectReport:
    report = yield  # a module-level importorskip skips the whole module at collection
    _fail_disallowed_skip(report)
    return report
