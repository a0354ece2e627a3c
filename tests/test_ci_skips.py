"""The CI rule of ``tests/conftest.py``: under ``CI=true`` a skip outside the allow-list fails, and every
run prints a skip summary. Checked on a small suite run by pytest itself (``pytester``) with our conftest."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

CONFTEST = Path(__file__).with_name("conftest.py")
SUITE = """
import shutil
import pytest

def test_passes():
    pass

def test_skips_for_a_missing_tool():
    pytest.skip("the frobnicate command line tool is needed")

@pytest.mark.skipif(True, reason="the openssl command line tool is needed")
def test_skipif_marker():
    pass

@pytest.fixture
def namespaces():
    pytest.skip("network namespaces need root (ip netns add); run the test as root")

def test_allowed(namespaces):
    pass
"""


@pytest.fixture
def suite(pytester: pytest.Pytester) -> pytest.Pytester:
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makepyfile(test_suite=SUITE)
    return pytester


def test_without_ci_skips_are_skips_and_summarised(
    suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("CI", raising=False)
    result = suite.runpytest_inprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, skipped=3)
    result.stdout.fnmatch_lines(
        [
            "*skip summary*",
            "3 skipped, 0 skips refused*",
            "*SKIP ?would fail in CI? *test_skips_for_a_missing_tool: the frobnicate*",
            "*SKIP ?would fail in CI? *test_skipif_marker: the openssl*",
            "*SKIP ?allowed in CI? *test_allowed: network namespaces need root*",
        ]
    )


@pytest.mark.parametrize("value", ["true", "1"])
def test_under_ci_a_skip_outside_the_allow_list_fails(
    suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch, value: str
) -> None:
    monkeypatch.setenv("CI", value)
    result = suite.runpytest_inprocess("-p", "no:cacheprovider")
    # The skip in the test body fails; the marker's skip happens at set-up, so it is an error.
    result.assert_outcomes(passed=1, failed=1, errors=1, skipped=1)
    result.stdout.fnmatch_lines(["*skipped under CI=true: the frobnicate command line tool is needed*"])
    result.stdout.fnmatch_lines(["*1 skipped, 2 skips refused*", "*SKIP ?allowed in CI? *test_allowed*"])
    assert "ensure-" in result.stdout.str()  # the failure says where the setup installs tools


def test_ci_false_is_not_ci(suite: pytest.Pytester, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CI", "false")
    suite.runpytest_inprocess("-p", "no:cacheprovider").assert_outcomes(passed=1, skipped=3)
