"""In CI (CI=true) a skip for something CI always has (an extra, ../shared/data, the policy-only venv,
FFmpeg) fails: there it means the environment is broken, and a skipped test cannot fail on what it guards."""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent


@pytest.mark.slow
def test_a_skip_for_something_missing_fails_in_ci_and_stays_a_skip_elsewhere(tmp_path):
    shutil.copy(TESTS / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_needs.py").write_text(
        "import pytest\n\n"
        "def test_data():\n    pytest.skip('needs ../shared/data (the Push-T demonstrations)')\n\n"
        "@pytest.mark.skipif(True, reason='needs the policy-only venv that tests/run.sh creates')\n"
        "def test_venv():\n    pass\n\n"
        "def test_extra():\n    pytest.importorskip('not_a_module_of_this_project')\n\n"
        "def test_not_applicable():\n    pytest.skip('this gymnasium-robotics prints no Adroit notice on import')\n"
    )

    def outcome(ci: bool) -> tuple[int, dict[str, int]]:
        env = {k: v for k, v in os.environ.items() if k != "CI"} | ({"CI": "true"} if ci else {})
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist", "."],
                              cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)  # fmt: skip
        counts = re.findall(r"(\d+) (failed|skipped|passed|errors?)", proc.stdout.strip().splitlines()[-1])
        return proc.returncode, {kind.rstrip("s"): int(n) for n, kind in counts}

    # a skipif mark fails in setup (an error), a skip in the test body fails the test; Adroit's does not apply
    code, counts = outcome(ci=True)
    assert code != 0 and counts.get("failed", 0) + counts.get("error", 0) == 3 and counts["skipped"] == 1, counts
    assert outcome(ci=False) == (0, {"skipped": 4})
    # a module-level importorskip skips at collection: in CI that fails (and stops the run), elsewhere it skips
    (tmp_path / "test_needs.py").write_text("import pytest\n\npytest.importorskip('not_a_module_of_this_project')\n\n"
                                             "def test_any():\n    pass\n")  # fmt: skip
    code, counts = outcome(ci=True)
    assert code != 0 and counts.get("error") == 1, counts
    assert outcome(ci=False) == (5, {"skipped": 1})  # pytest's 5: no test collected, the module skipped
