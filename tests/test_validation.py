"""Everything is checked before any work: options and config keys with their ranges (exit 2), dataset
files field by field (exit 1), each in one line naming the option or the file and field."""

import json
import subprocess
import sys

import pytest

from arpctl.cli import main
from cli_checks import one_error_line
from mw_fixtures import TASK
from run_fixtures import QUICK, write_plain_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_plain_dataset(tmp_path_factory.mktemp("data") / "d")


@pytest.mark.parametrize("options, needle", [
    (["--batch-size", "-5"], "--batch-size (train.batch_size): expected >= 1, got -5"),
    (["--lr", "-1"], "--lr (train.lr): expected > 0"),
    (["--steps-per-epoch", "-3"], "--steps-per-epoch"),
    (["--downsample", "0"], "--downsample (tokenizer.downsample): expected >= 1"),
    (["--horizon", "0"], "--horizon (tokenizer.horizon)"),
    (["--execute-steps", "0"], "--execute-steps (train.execute_steps): expected >= 1"),
    (["--execute-steps", "33"], "--execute-steps (train.execute_steps): 33 exceeds the chunk length"),
    (["--tokenizer-epochs", "0"], "--tokenizer-epochs"),
    (["--tokenizer-epochs", "-1"], "--tokenizer-epochs"),
    (["--policy-epochs", "-1"], "--policy-epochs"),
    (["--head", "ddpm", "--set", "head.ddpm_infer_steps=0"], "--ddpm-steps (head.ddpm_infer_steps)"),  # TINY sets it
    (["--head", "flow", "--flow-steps", "0"], "--flow-steps (head.flow_steps)"),
    (["--set", "tokenizer.width=0"], "tokenizer.width: expected >= 1, got 0"),
    (["--set", "train.batch_size=0"], "train.batch_size"),
    (["--set", "train.lr=NaN"], "--lr (train.lr): expected a finite number > 0, got nan"),
    (["--set", "prior.heads=3"], "prior.heads: prior.dim 32 is not divisible by 3 heads"),
    (["--set", "train.seed=1.5"], "--set train.seed: expected an integer, got '1.5'"),
    (["--eval-every", "1", "--eval-task", "reach-v3"], "--eval-task 'reach-v3'"),
])
def test_bad_train_options_exit_2_before_any_work(data, tmp_path, capsys, options, needle):
    run = tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), *QUICK, *options]) == 2
    assert needle in one_error_line(capsys)
    assert not run.exists()


def test_a_seed_given_as_an_integral_number_is_stored_as_an_int(data, tmp_path):
    from arpctl.config import RunConfig, apply_override

    cfg = RunConfig()
    apply_override(cfg, "train.seed=2.0")
    assert cfg.train.seed == 2 and isinstance(cfg.train.seed, int)


def _damage(dataset, what):
    meta = dataset / "meta"
    if what == "stats-nan":
        stats = json.loads((meta / "stats.json").read_text())
        stats["action"]["min"][1] = float("nan")
        (meta / "stats.json").write_text(json.dumps(stats))
    elif what == "stats-invalid":
        (meta / "stats.json").write_text("{not json")
    elif what == "stats-missing":
        (meta / "stats.json").unlink()
    elif what == "tasks-truncated":
        data = (meta / "tasks.parquet").read_bytes()
        (meta / "tasks.parquet").write_bytes(data[: len(data) // 2])
    else:
        info = json.loads((meta / "info.json").read_text())
        if what == "fps-fast":
            info["fps"] = "fast"
        else:
            del info["features"]["action"]["shape"]
        (meta / "info.json").write_text(json.dumps(info))


@pytest.mark.parametrize("what, needle", [
    ("stats-nan", "meta/stats.json: action.min: expected 4 finite numbers"),
    ("stats-invalid", "meta/stats.json: not valid JSON"),
    ("stats-missing", "meta/stats.json: missing"),
    ("tasks-truncated", "meta/tasks.parquet: not a readable parquet file"),
    ("fps-fast", "meta/info.json: field 'fps': expected a number > 0, got 'fast'"),
    ("no-shape", "meta/info.json: feature 'action' has no shape"),
])
def test_bad_dataset_files_are_one_line_exit_1(tmp_path, capsys, what, needle):
    dataset = write_plain_dataset(tmp_path / "d")
    _damage(dataset, what)
    assert main(["train", str(dataset), "--out", str(tmp_path / "run"), *QUICK]) == 1
    assert needle in one_error_line(capsys)
    assert not (tmp_path / "run").exists()
    assert main(["info", str(dataset)]) == 1
    assert needle in one_error_line(capsys)


@pytest.fixture(scope="module")
def finished_run(data, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "run"
    assert main(["train", str(data), "--out", str(run), *QUICK]) == 0
    return run


@pytest.mark.parametrize("options, needle", [
    (["--episodes", "0"], "--episodes: expected >= 1, got 0"),
    (["--execute-steps", "0"], "--execute-steps: expected >= 1, got 0"),
    (["--execute-steps", "-2"], "--execute-steps: expected >= 1"),
    (["--execute-steps", "33"], "--execute-steps: expected 1..32 (the run's chunk length), got 33"),
])
def test_bad_eval_options_exit_2_before_any_rollout(finished_run, capsys, options, needle):
    capsys.readouterr()
    assert main(["eval", str(finished_run), "--task", TASK, *options]) == 2
    assert needle in one_error_line(capsys)


@pytest.mark.parametrize("options, needle", [
    (["--episodes", "0"], "--episodes: expected >= 1, got 0"),
    (["--seed", "-1"], "--seed: expected >= 0, got -1"),
    (["--action-noise", "nan"], "--action-noise: expected a finite number >= 0.0, got nan"),
    (["--image-size", "7"], "--image-size: expected an even number >= 8, got 7"),
])
def test_bad_collect_options_exit_2(tmp_path, capsys, options, needle):
    out = tmp_path / "d"
    assert main(["collect", "metaworld", "--task", TASK, "--out", str(out), *options]) == 2
    assert needle in one_error_line(capsys)
    assert not out.exists()


def test_ablate_checks_every_cell_option_before_collecting(tmp_path, capsys):
    out = tmp_path / "abl"
    for bad, named in ((["--set", "train.lr=NaN"], "train.lr"), (["--policy-epochs", "0"], "--policy-epochs"),
                       (["--episodes", "0"], "--episodes"), (["--jobs", "0"], "--jobs"),
                       (["--image-size", "7"], "--image-size"), (["--eval-workers", "-1"], "--eval-workers")):
        assert main(["ablate", "core", "--task", TASK, "--out", str(out), *bad]) == 2
        assert named in one_error_line(capsys)
    assert not out.exists()


def test_ablate_parses_each_cell_as_train_would(tmp_path, capsys):
    """A variant flag `arpctl train` does not know stops the grid before anything runs, naming the cell."""
    spec = tmp_path / "typo.toml"
    spec.write_text('title = "t"\ncaption = "c"\nmarker_columns = []\n'
                    '[metric]\nkey = "success_rate"\nlabel = "S"\nunit = "%"\nhigher_is_better = true\n'
                    '[[variants]]\nname = "irh"\nlabel = "IRH"\nargs = ["--head", "irh"]\ndefault = true\n'
                    '[[variants]]\nname = "typo"\nlabel = "Typo"\nargs = ["--irh-stepz", "3"]\n')
    out = tmp_path / "abl"
    assert main(["ablate", str(spec), "--task", TASK, "--out", str(out), "--baseline", "bc"]) == 2
    line = one_error_line(capsys)
    assert f"cell {TASK}/typo/seed-0:" in line and "--irh-stepz" in line
    assert not out.exists()


def test_stderr_carries_only_arpctl_lines(tmp_path):
    """PyOpenGL's "No OpenGL_accelerate module loaded" came first on stderr of every collect."""
    done = subprocess.run([sys.executable, "-m", "arpctl", "collect", "metaworld", "--task", TASK, "--episodes", "1",
                           "--image-size", "16", "--max-steps", "200", "--out", str(tmp_path / "d"), "--no-progress"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
