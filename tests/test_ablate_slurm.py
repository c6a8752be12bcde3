"""`ablate core --emit slurm DIR`: the emitted scripts run the grid when submitted.

There is no Slurm here, so `sbatch` is a mock: a script on PATH that runs every array task of the
script it is given locally, in order, and refuses a job whose afterok dependency did not succeed.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import arpctl
from arpctl.cli import main
from mw_fixtures import TINY_SET, collect_demos

FAKE_SBATCH = r'''#!/usr/bin/env python3
import os, re, subprocess, sys
ledger = os.environ["FAKE_SBATCH_LEDGER"]
args, script = sys.argv[1:-1], sys.argv[-1]
rows = [line.split() for line in open(ledger)] if os.path.exists(ledger) else []
for arg in args:
    if arg.startswith("--dependency="):
        kind, _, job = arg.split("=", 1)[1].partition(":")
        if kind != "afterok" or not any(r[0] == job for r in rows) or any(r[0] == job and r[3] != "0" for r in rows):
            sys.exit(f"sbatch (mock): dependency {kind}:{job} not satisfied")
first, last = map(int, re.search(r"^#SBATCH --array=(\d+)-(\d+)$", open(script).read(), re.M).groups())
job = str(1000 + len({r[0] for r in rows}))
for task in range(first, last + 1):
    env = dict(os.environ, SLURM_ARRAY_JOB_ID=job, SLURM_ARRAY_TASK_ID=str(task))
    code = subprocess.run(["bash", script], env=env, stdout=sys.stderr).returncode  # a log, not sbatch's output
    with open(ledger, "a") as f:
        f.write(f"{job} {task} {os.path.basename(script)} {code}\n")
print(job + ";cluster")
'''

@pytest.fixture
def slurm_here(tmp_path, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(FAKE_SBATCH)
    (bin_dir / "sbatch").chmod(0o755)
    root = str(Path(arpctl.__file__).resolve().parents[1])
    env = dict(os.environ, PATH=f"{bin_dir}{os.pathsep}{os.environ['PATH']}", ARPCTL=f"{sys.executable} -m arpctl",
               FAKE_SBATCH_LEDGER=str(tmp_path / "ledger"),
               PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
    return env, tmp_path / "ledger"


def test_emitted_scripts_run_the_core_grid(tmp_path, slurm_here, capsys):
    env, ledger = slurm_here
    demos = collect_demos(tmp_path)
    abl, scripts = tmp_path / "abl", tmp_path / "slurm"
    args = ["ablate", "core", "--dataset", str(demos), "--offline", "--seeds", "1", "--out", str(abl),
            "--tokenizer-epochs", "1", "--policy-epochs", "1", *TINY_SET, "--device", "cpu", "--no-progress"]
    assert main([*args, "--emit", "slurm", str(scripts)]) == 0
    assert capsys.readouterr().out.strip() == str(scripts / "submit.sh")
    assert sorted(p.name for p in scripts.iterdir()) == ["logs", "submit.sh", "wave-0.sbatch", "wave-1.sbatch",
                                                         "wave-2.sbatch"]
    assert "#SBATCH --array=0-0" in (scripts / "wave-0.sbatch").read_text()  # --prepare
    assert "#SBATCH --array=0-1" in (scripts / "wave-1.sbatch").read_text()  # the two Stage I owners
    assert "--device cpu" in (scripts / "wave-2.sbatch").read_text()
    # nothing ran yet, nothing was written but the scripts
    assert not abl.exists()

    done = subprocess.run(["bash", str(scripts / "submit.sh"), "--partition=debug"], env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [line.split() for line in ledger.read_text().splitlines()]
    # the folder was prepared first, then the tokenizers' wave, then the cells that reuse them
    assert [(r[2], r[1], r[3]) for r in rows] == [("wave-0.sbatch", "0", "0"),
                                                  ("wave-1.sbatch", "0", "0"), ("wave-1.sbatch", "1", "0"),
                                                  ("wave-2.sbatch", "0", "0"), ("wave-2.sbatch", "1", "0")]

    assert main(["ablate", "table", str(abl), "--format", "json"]) == 0
    table = json.loads(capsys.readouterr().out)
    assert [cell["n"] for row in table["rows"] for cell in row["cells"].values()] == [1, 1, 1, 1]
    # emitting again (--force replaces the scripts, never the ablation) writes no work: all is finished
    assert main([*args, "--emit", "slurm", str(scripts), "--force"]) == 0
    assert sorted(p.name for p in scripts.iterdir()) == ["logs", "submit.sh"]


def test_emit_wants_slurm_and_not_plan(tmp_path, capsys):
    common = ["ablate", "core", "--task", "reach-v3", "--out", str(tmp_path / "abl")]
    assert main([*common, "--emit", "pbs", str(tmp_path / "s")]) == 2
    assert "--emit slurm DIR" in capsys.readouterr().err
    assert main([*common, "--emit", "slurm", str(tmp_path / "s"), "--plan"]) == 2


def test_ablate_on_cuda_without_one_fails_before_any_cell(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert main(["ablate", "core", "--task", "reach-v3", "--out", str(tmp_path / "abl"), "--device", "cuda"]) == 1
    assert "CUDA is not available" in capsys.readouterr().err
    assert not (tmp_path / "abl").exists()


def test_emit_force_never_replaces_a_folder_arpctl_did_not_write(tmp_path, capsys):
    precious = tmp_path / "thesis"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    args = ["ablate", "core", "--task", "reach-v3", "--out", str(tmp_path / "abl"),
            "--emit", "slurm", str(precious), "--force"]
    assert main(args) == 2
    assert "submit.sh" in capsys.readouterr().err
    assert (precious / "thesis.tex").read_text() == "years of work"


@pytest.mark.parametrize("where", ["abl", "abl/scripts", "."])
def test_emit_dir_may_not_overlap_the_ablation(tmp_path, capsys, where):
    """DIR inside --out (or --out inside DIR) would be deleted by --force or by the ablation itself."""
    scripts = tmp_path / where
    assert main(["ablate", "core", "--task", "reach-v3", "--out", str(tmp_path / "abl"),
                 "--emit", "slurm", str(scripts)]) == 2
    err = capsys.readouterr().err.strip()
    assert f"--emit slurm {scripts}:" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "abl").exists() and not (scripts / "submit.sh").exists()
