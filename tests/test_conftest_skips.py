"""tests/conftest.py fails a skip whose reason is not on ALLOWED_SKIPS (a missing test extra would
otherwise skip silently): run on a scratch suite with our conftest, in a separate pytest."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

CONFTEST = Path(__file__).with_name("conftest.py")

SUITE = """
import pytest

def test_passes():
    assert True

def test_no_cuda():
    pytest.skip("no CUDA device here: the CPU/CUDA comparison runs where one is")

@pytest.mark.skipif(True, reason="needs CUDA")
def test_marked_cuda():
    pass

def test_missing_extra():
    pytest.importorskip("no_such_module_gk_h8", reason="the opt-in codecs need it")

@pytest.mark.skipif(True, reason="forgot why")
def test_marked_for_no_good_reason():
    pass

@pytest.mark.xfail(reason="known", strict=False)
def test_expected_failure():
    assert False

def test_samples(samples):
    assert samples.is_dir()
"""

MODULE_SKIP = """
import pytest
pytest.importorskip("no_such_module_gk_h8_either")

def test_never_runs():
    pass
"""


def test_a_skip_for_a_reason_not_allowed_fails(tmp_path: Path) -> None:
    (tmp_path / "pytest.ini").write_text("[pytest]\n")
    (tmp_path / "conftest.py").write_text(CONFTEST.read_text())
    (tmp_path / "test_suite.py").write_text(SUITE)
    (tmp_path / "test_module_skip.py").write_text(MODULE_SKIP)
    res = subprocess.run(
        # (a module skipped at collection for such a reason is a collection error, which stops a
        # run as an import error does; here the run goes on to show the rest)
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-rfs",
            "-p",
            "no:cacheprovider",
            "--continue-on-collection-errors",
        ]
        + [str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"GKDATA_SAMPLES": str(tmp_path / "nowhere"), "PATH": "/usr/bin:/bin"},
        timeout=300,
    )
    out = res.stdout
    assert res.returncode == 1, out
    # the allowed: two CUDA skips and the absent samples; not allowed: the missing module in a test
    # (a failure), the skipif without a listed reason (at setup: an error) and the module skipped
    # at collection (an error)
    summary = out.strip().splitlines()[-1]
    counts = {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", summary)}
    assert counts == {"failed": 1, "passed": 1, "skipped": 3, "xfailed": 1, "errors": 2}, summary
    assert "no_such_module_gk_h8" in out and "forgot why" in out and "no_such_module_gk_h8_either" in out
    assert out.count("not on tests/conftest.py's ALLOWED_SKIPS") >= 3
