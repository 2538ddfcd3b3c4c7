"""The console scripts answer a user's mistake with one line and a non-zero status, never a traceback."""

import subprocess
from pathlib import Path

import pytest

from helpers import BIN, offline_env

README_PATH = Path(__file__).resolve().parents[1] / "README.md"


def _cases(tmp):
    existing = tmp / "exists"
    existing.mkdir()
    bad_json = tmp / "bad.json"
    bad_json.write_text("{not json")
    return [
        (["lerobot-cot-convert-pusht", "/nonexistent.zarr", str(tmp / "o1")], "not a Push-T replay zarr"),
        (["lerobot-cot-convert-pusht", str(README_PATH), str(tmp / "o2")], "not a Push-T replay zarr"),
        (["lerobot-cot-convert-pusht", "/nonexistent.zarr", str(tmp / "o3"), "--episodes", "x"], "invalid int"),
        (["lerobot-cot-nfe-sweep", "/nonexistent", f"--out={tmp / 's'}"], "has no config.json"),
        (["lerobot-cot-nfe-sweep", f"--out={tmp / 's'}", "--merge", "/nonexistent.json"], "No such file"),
        (["lerobot-cot-nfe-sweep", f"--out={tmp / 's'}", "--merge", str(bad_json)], "Expecting property name"),
        (["lerobot-cot-nfe-sweep", "/nonexistent", f"--out={tmp / 's'}", "--grid=warp:3"], "has no config.json"),
        (["lerobot-cot-maze-eval", "/nonexistent", f"--out={tmp / 'm'}"], "has no config.json"),
        (["lerobot-cot-maze-demos", str(existing), "--episodes", "2"], "exists"),
        (["lerobot-cot-maze-demos", str(tmp / "d"), "--episodes", "0"], "--episodes must be >= 1"),
    ]


@pytest.mark.slow
def test_user_errors_are_one_line(tmp_path):
    for cmd, expected in _cases(tmp_path):
        proc = subprocess.run(
            [str(BIN / cmd[0]), *cmd[1:]], env=offline_env(tmp_path), capture_output=True, text=True,
            timeout=300,
        )  # fmt: skip
        err = proc.stderr
        assert proc.returncode == 2, (cmd, proc.returncode, err[-2000:])
        assert "Traceback" not in err, (cmd, err[-3000:])
        lines = [ln for ln in err.splitlines() if f"{cmd[0]}: error:" in ln]
        assert len(lines) == 1 and expected in lines[0], (cmd, err[-2000:])


def test_the_decorator_keeps_bugs_loud(monkeypatch, capsys):
    from lerobot_cot.cli import one_line_errors

    @one_line_errors("prog")
    def user_error():
        raise FileExistsError("out exists;\n  pick another folder")

    @one_line_errors("prog")
    def bug():
        raise AttributeError("a bug")

    with pytest.raises(SystemExit) as e:
        user_error()
    assert e.value.code == 2
    assert capsys.readouterr().err == "prog: error: out exists; pick another folder\n"
    with pytest.raises(AttributeError):
        bug()
    monkeypatch.setenv("LEROBOT_COT_TRACEBACK", "1")
    with pytest.raises(FileExistsError):
        user_error()


ADROIT_NOTICE = "reward functions were updated"  # Gymnasium-Robotics' notice about its Adroit hand envs


def test_only_the_adroit_notice_is_dropped(monkeypatch):
    farama = pytest.importorskip("farama_notifications")
    from lerobot_cot.cli import one_line_errors

    adroit = "AdroitHandDoorDense-v1 environment's reward functions were updated in v1.2.1 ..."
    fake = {"gymnasium_robotics": {"1.4.2": adroit, "9.9.9": "another notice"}, "gymnasium": {"1.4.2": adroit}}
    monkeypatch.setattr(farama, "notifications", fake)
    one_line_errors("prog")(lambda: None)()  # every console script runs through this wrapper
    # the Adroit entry of gymnasium_robotics goes; its other notices and other packages' stay
    assert fake == {"gymnasium_robotics": {"9.9.9": "another notice"}, "gymnasium": {"1.4.2": adroit}}


@pytest.mark.slow
def test_a_maze_tool_prints_no_adroit_notice(tmp_path):
    import sys

    pytest.importorskip("gymnasium_robotics")
    env = offline_env(tmp_path)
    plain = subprocess.run([sys.executable, "-c", "import gymnasium_robotics"], env=env, capture_output=True,
                           text=True, timeout=120)  # fmt: skip
    if ADROIT_NOTICE not in plain.stderr:
        pytest.skip("this gymnasium-robotics prints no Adroit notice on import")
    proc = subprocess.run([str(BIN / "lerobot-cot-maze-demos"), str(tmp_path / "d"), "--episodes", "1"], env=env,
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "wrote 1 episodes" in proc.stdout  # it did import gymnasium-robotics: it built the maze
    assert ADROIT_NOTICE not in proc.stderr and "Adroit" not in proc.stderr
