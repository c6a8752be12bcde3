"""The CLI shell: fast --help without torch, exit codes, errors on one line."""

import subprocess
import sys

import pytest

from arpctl.cli import main
from arpctl.commands import COMMANDS


def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_help_imports_no_heavy_module():
    result = run_python(
        "import sys\n"
        "from arpctl.cli import build_parser\n"
        "build_parser()\n"
        "heavy = [m for m in ('torch', 'mujoco', 'metaworld', 'h5py', 'rosbags', 'cv2', 'av', 'matplotlib')"
        " if m in sys.modules]\n"
        "print(heavy)\n")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "usage: arpctl " + command in out


def test_usage_error_exits_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train"])  # the dataset argument is missing
    assert exc.value.code == 2


def test_unknown_dataset_is_one_line_exit_1(tmp_path, capsys):
    code = main(["train", str(tmp_path / "nope"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and str(tmp_path / "nope") in err[0]
    assert "Traceback" not in err[0]
    assert not (tmp_path / "run").exists()


def test_set_override_errors_are_usage_errors(tmp_path, capsys):
    code = main(["ablate", "nonexistent-table", "--out", str(tmp_path / "a"), "--task", "reach-v3"])
    assert code == 2
    assert "core" in capsys.readouterr().err  # lists the valid tables
