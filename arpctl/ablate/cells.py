"""Ablation grids: a spec x columns (tasks or datasets) x seeds -> cells; each cell is a normal run folder.

Layout of an ablation folder:
  ablation.json                 what was asked (table, columns and their datasets, seeds, budget, options)
  data/<task>/                  demos collected for --task columns
  cells/<column>/<variant>/seed-<s>/    an `arpctl train` run (+ offline.json when scored offline)
  cells/<column>/baseline-bc/seed-<s>/  with --baseline bc: the BC baseline on the same data and seeds
  curves.png, tsne.png          with --plot

Cells that only differ in Stage II share one Stage I: the first of them trains it, the others
start from it with `--tokenizer-from` (the plan puts them in a later wave). Finished cells are
reused; interrupted ones resume.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from arpctl.ablate.specs import BASELINES, AblationSpec, load_spec
from arpctl.config import TrainConfig
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.fsutil import atomic_write_json, read_json
from arpctl.util.progress import Progress

log = logging.getLogger("arpctl")

MANIFEST = "ablation.json"
OFFLINE = "offline.json"

# Training budgets (epochs) and the evaluation protocol. "paper": train's default budget (read from
# TrainConfig, so it follows a change of the defaults), its 20 episodes per evaluation, 10 evaluations
# over Stage II, top-5 score. "small": minutes per cell on a laptop CPU.
PAPER_EVALUATIONS = 10
_DEFAULTS = TrainConfig()
BUDGETS = {
    "small": {"tokenizer_epochs": 40, "policy_epochs": 40, "eval_every": 10, "eval_episodes": 10},
    "paper": {"tokenizer_epochs": _DEFAULTS.tokenizer_epochs, "policy_epochs": _DEFAULTS.policy_epochs,
              "eval_every": max(_DEFAULTS.policy_epochs // PAPER_EVALUATIONS, 1),
              "eval_episodes": _DEFAULTS.eval_episodes},
}
BUDGET_FLAGS = {key: "--" + key.replace("_", "-") for key in BUDGETS["paper"]}
# Stage I options: cells agreeing on all of these (and on the seed) can share one tokenizer
STAGE_ONE_FLAGS = ("--preset", "--quantizer", "--fsq-levels", "--vq-codebook-size", "--vq-commitment", "--lfq-bits",
                   "--lfq-entropy-weight", "--decoder", "--align-weight", "--align-temperature", "--horizon",
                   "--downsample", "--tokenizer-epochs", "--lr", "--history", "--batch-size",
                   "--val-episodes", "--steps-per-epoch", "--seed")


@dataclass
class Column:
    name: str                 # a task name or a dataset folder name
    dataset: str              # the dataset the column's cells train on
    simulator_task: str = ""  # Meta-World task to evaluate on ("" = score offline)


@dataclass
class Plan:
    table: str
    columns: list[Column]
    seeds: int
    budget: str
    options: list[str] = field(default_factory=list)   # extra `arpctl train` flags for every cell
    baselines: list[str] = field(default_factory=list)  # names in specs.BASELINES: one more row each

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, doc: dict) -> "Plan":
        return cls(doc["table"], [Column(**c) for c in doc["columns"]], doc["seeds"], doc["budget"],
                   doc.get("options", []), doc.get("baselines", []))


@dataclass
class Cell:
    column: Column
    variant: str
    seed: int
    folder: Path
    train_args: list[str]
    tokenizer_from: Path | None = None   # another cell whose Stage I this one reuses

    @property
    def id(self) -> str:
        return f"{self.column.name}/{self.variant}/seed-{self.seed}"

    def train_command(self) -> list[str]:
        cmd = ["arpctl", "train", self.column.dataset, "--out", str(self.folder), *self.train_args]
        if self.tokenizer_from is not None:
            cmd += ["--stage", "policy", "--tokenizer-from", str(self.tokenizer_from)]
        return cmd

    def eval_command(self) -> list[str] | None:
        if self.column.simulator_task:
            return None  # the training run evaluates in the simulator itself (--eval-every)
        return ["arpctl", "eval", str(self.folder), "--dataset", self.column.dataset, "--no-progress"]


def _flag_value(args: list[str], flag: str) -> str | None:
    value = None
    for i, arg in enumerate(args[:-1]):
        if arg == flag:
            value = args[i + 1]
    return value


def stage_one_signature(args: list[str]) -> tuple:
    return tuple((flag, _flag_value(args, flag)) for flag in STAGE_ONE_FLAGS)


def _without_flags(args: list[str], flags) -> list[str]:
    """`args` less each of `flags` and its value."""
    kept, skip = [], False
    for arg in args:
        if skip:
            skip = False
        elif arg in flags:
            skip = True
        else:
            kept.append(arg)
    return kept


def _train_args(plan: Plan, column: Column, seed: int, own_args: list[str]) -> list[str]:
    """A cell's `arpctl train` flags: the seed, the budget, the plan's options, then its own.

    A budget override among the plan's options (`--policy-epochs 300`) replaces the budget's value
    in place, so a cell's command names each budget flag once.
    """
    budget = BUDGETS[plan.budget]

    def flag(key: str) -> list[str]:
        name = BUDGET_FLAGS[key]
        return [name, _flag_value(plan.options, name) or str(budget[key])]

    args = ["--seed", str(seed), *flag("tokenizer_epochs"), *flag("policy_epochs")]
    if column.simulator_task:  # offline columns never evaluate in a simulator: no evaluation flags
        args += [*flag("eval_every"), *flag("eval_episodes"), "--eval-task", column.simulator_task,
                 "--val-episodes", "0"]
    options = _without_flags(plan.options, BUDGET_FLAGS.values())
    return args + [*options, *own_args, "--no-progress", "--no-plot"]


def build_cells(plan: Plan, spec: AblationSpec, root: Path) -> list[Cell]:
    cells = []
    for column in plan.columns:
        owners: dict[tuple, Cell] = {}
        for seed in range(plan.seeds):
            for variant in spec.variants:
                cell = Cell(column, variant.name, seed, root / "cells" / column.name / variant.name / f"seed-{seed}",
                            _train_args(plan, column, seed, variant.args))
                owner = owners.setdefault(stage_one_signature(cell.train_args), cell)
                if owner is not cell:
                    cell.tokenizer_from = owner.folder
                cells.append(cell)
            for name in plan.baselines:  # no Stage I to share: a baseline is its own policy
                baseline = BASELINES[name]
                cells.append(Cell(column, baseline.name, seed,
                                  root / "cells" / column.name / baseline.name / f"seed-{seed}",
                                  _train_args(plan, column, seed, baseline.args)))
    return cells


def cell_finished(cell: Cell) -> bool:
    from arpctl.train.run_folder import stage_done

    if not stage_done(cell.folder, "policy"):
        return False
    return bool(cell.column.simulator_task) or (cell.folder / OFFLINE).is_file()


def cell_result(cell: Cell):
    """(the cell's number, what its seed measured for the bootstrap), or None when unfinished.

    The number is the top-5 success score, or the offline refined-action L1.
    """
    from arpctl.ablate.significance import value_sample
    from arpctl.train.run_folder import EVAL_FILE, top5_score
    from arpctl.util.jsonl import read_jsonl

    if not cell_finished(cell):
        return None
    if cell.column.simulator_task:
        records = read_jsonl(cell.folder / EVAL_FILE, bad_lines="skip")
        if not records:
            return None
        return top5_score([r["success_rate"] for r in records]), evaluation_sample(cell.seed, records)
    l1 = float(read_json(cell.folder / OFFLINE)["refined_l1"])
    return l1, value_sample(cell.seed, l1)


def evaluation_sample(seed: int, records: list[dict]):
    """The episodes of a run's evaluations (eval.jsonl records) as a bootstrap sample.

    Records hold their episodes' 0/1 outcomes in `successes`; older ones only a success rate and
    an episode count, from which the counts (all the bootstrap of one evaluation needs) are
    rebuilt, without an episode order to pair on. Evaluations of different sizes are resampled
    at the seed level only.
    """
    from arpctl.ablate.significance import SeedSample, TOP, episode_sample

    stored = all(isinstance(r.get("successes"), list) and len(r["successes"]) == r.get("episodes")
                 for r in records)
    sizes = {len(r["successes"]) if stored else r.get("episodes") for r in records}
    if len(sizes) != 1 or not isinstance(next(iter(sizes)), int) or next(iter(sizes)) < 1:
        import numpy as np

        return SeedSample(seed, np.array([[r["success_rate"]] for r in records]), top=TOP)
    if stored:
        return episode_sample(seed, [[int(bool(x)) for x in r["successes"]] for r in records])
    n = sizes.pop()
    rebuilt = []
    for r in records:
        k = round(r["success_rate"] * n)
        rebuilt.append([1] * k + [0] * (n - k))
    return episode_sample(seed, rebuilt, paired=False)


PREPARE = "prepare"  # the plan's first line: write the ablation folder, collect its demos


def wave_of(cell: Cell) -> int:
    """1: trains its own Stage I (after wave 0, `prepare`); 2: starts from a wave-1 cell's Stage I."""
    return 1 if cell.tokenizer_from is None else 2


def plan_lines(cells: list[Cell], prepare: list[str], prepared: bool, runtime: list[str] = ()) -> list[dict]:
    """One JSON-able record per step, in waves: wave 0 `prepare` (the ablation folder and its data),
    wave 1 the cells that train a Stage I, wave 2 the cells that reuse one (after their owner).
    `runtime` (e.g. --device cuda) is added to the cells' commands."""
    lines = [{"cell": PREPARE, "wave": 0, "after": None, "finished": prepared,
              "command": " ".join(shlex.quote(a) for a in prepare)}]
    for cell in cells:
        commands = [cell.train_command() + list(runtime)]
        if cell.eval_command():
            commands.append(cell.eval_command() + list(runtime) + [">", str(cell.folder / OFFLINE)])
        lines.append({"cell": cell.id, "wave": wave_of(cell),
                      "after": PREPARE if cell.tokenizer_from is None else
                      next(c.id for c in cells if c.folder == cell.tokenizer_from),
                      "finished": cell_finished(cell),
                      "command": " && ".join(" ".join(shlex.quote(a) if a != ">" else a for a in cmd)
                                             for cmd in commands)})
    return lines


def _arpctl() -> list[str]:
    return [sys.executable, "-m", "arpctl"]


def cell_script(cell: Cell, arpctl: str, runtime: list[str] = (), threads: int | None = None) -> str:
    """The bash line that trains a cell (resuming it when it has a config) and scores it offline
    when it has no simulator. `arpctl` is inserted as written (a path, or `$ARPCTL` in a batch
    script); `runtime` (e.g. --device cuda) reaches both commands and is not part of the plan.
    `threads`: the cell's share of the cores, when cells run side by side here."""
    folder = shlex.quote(str(cell.folder))
    # a share of the cores each: the cells fill them, and an evaluation process beside each would
    # oversubscribe them (two reach cells side by side took 1.23x as long; CHANGELOG). --set wins over it.
    shared = ["--threads", str(threads), "--eval-async", "off"] if threads else []
    extra = list(runtime) + shared
    parts = [f"{arpctl} {shlex.join(cell.train_command()[1:] + extra)} "
             f"$(test -f {folder}/config.json && echo --resume)"]
    if cell.eval_command():
        offline = shlex.quote(str(cell.folder / OFFLINE))
        parts.append(f"{arpctl} {shlex.join(cell.eval_command()[1:] + list(runtime))} > {offline}.tmp "
                     f"&& mv {offline}.tmp {offline}")
    return " && ".join(parts)


def run_cell(cell: Cell, threads: int, runtime: list[str] = ()) -> subprocess.Popen:
    """Start a cell's training (and offline scoring) as a child process; its log goes beside its folder."""
    cell.folder.parent.mkdir(parents=True, exist_ok=True)
    log_path = cell.folder.parent / f".{cell.folder.name}.log"
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    with open(log_path, "ab") as log_file:
        return subprocess.Popen(["bash", "-c", cell_script(cell, shlex.join(_arpctl()), runtime, threads)],
                                stdout=log_file, stderr=subprocess.STDOUT, env=env)


def run_cells(cells: list[Cell], jobs: int, progress: bool = True, runtime: list[str] = ()) -> list[str]:
    """Run every unfinished cell, `jobs` at a time, owners before the cells that reuse their Stage I.

    Returns the ids of the cells that failed (their logs are beside their folders).
    """
    cores = os.cpu_count() or 1
    threads = max(1, cores // max(jobs, 1))
    todo = [c for c in cells if not cell_finished(c)]
    failed: list[str] = []
    running: dict[str, tuple[Cell, subprocess.Popen]] = {}
    done_ids = {c.id for c in cells if c not in todo}
    owner_of = {c.id: next((o.id for o in cells if o.folder == c.tokenizer_from), None) for c in cells}
    with Progress(len(cells), "ablation cells", unit="cell", enabled=progress) as bar:
        bar.n = len(done_ids)
        while todo or running:
            ready = [c for c in todo if owner_of[c.id] is None or owner_of[c.id] in done_ids]
            blocked = [c for c in todo if owner_of[c.id] in failed]
            for cell in blocked:
                todo.remove(cell)
                failed.append(cell.id)
            while ready and len(running) < jobs:
                cell = ready.pop(0)
                todo.remove(cell)
                log.debug("starting %s", cell.id)
                running[cell.id] = (cell, run_cell(cell, threads, runtime))
            if not running:
                continue
            finished_id = _wait_any(running, lambda: bar.refresh(running=_running_status(running)))
            cell, proc = running.pop(finished_id)
            if proc.returncode == 0 and cell_finished(cell):
                done_ids.add(cell.id)
            else:
                failed.append(cell.id)
                log.warning("ablation cell %s failed (exit %s); see %s", cell.id, proc.returncode,
                            cell.folder.parent / f".{cell.folder.name}.log")
            bar.update(1, failed=len(failed))
    return failed


def _wait_any(running: dict[str, tuple[Cell, subprocess.Popen]], tick) -> str:
    import time

    while True:
        for cell_id, (_, proc) in running.items():
            if proc.poll() is not None:
                return cell_id
        tick()
        time.sleep(0.5)


def _running_status(running: dict[str, tuple[Cell, subprocess.Popen]]) -> str:
    """`variant/seed-s:stage epoch` of each running cell, from the last line of its metrics."""
    from arpctl.util.jsonl import read_jsonl

    parts = []
    for cell, _ in running.values():
        records = read_jsonl(cell.folder / "metrics.jsonl", bad_lines="skip")
        where = f"{records[-1]['stage']} {records[-1]['epoch']}" if records else "starting"
        parts.append(f"{cell.variant}/seed-{cell.seed}:{where}")
    return ", ".join(parts)


def table_of(plan: Plan, spec: AblationSpec, cells: list[Cell]):
    from arpctl.ablate.tables import Column as TableColumn, table_for_spec

    values: dict[tuple[str, str], list[float]] = {}
    samples: dict[tuple[str, str], list] = {}
    for cell in cells:
        result = cell_result(cell)
        if result is not None:
            values.setdefault((cell.variant, cell.column.name), []).append(result[0])
            samples.setdefault((cell.variant, cell.column.name), []).append(result[1])
    offline = not all(c.simulator_task for c in plan.columns)
    columns = [TableColumn(c.name, higher_is_better=not offline, unit="" if offline else "%") for c in plan.columns]
    table = table_for_spec(spec, columns, values, samples=samples, baselines=plan.baselines)
    if offline:
        table.caption = f"{spec.title}. Offline action error (L1, normalised units; lower is better)."
    return table


def load_plan(root: Path) -> Plan:
    path = root / MANIFEST
    if not path.is_file():
        raise ArpctlError(f"{root}: not an ablation folder (no {MANIFEST})")
    return Plan.from_dict(read_json(path))


def check_plan(root: Path, plan: Plan) -> tuple[Plan, bool]:
    """(the plan `root` holds once `plan` is saved there, whether it holds that already); writes nothing.

    A plan that only adds baselines to a stored one extends it (its cells are new folders, the
    others stay valid); one that omits stored baselines keeps them. Any other difference is refused.
    """
    path = root / MANIFEST
    if not path.is_file():
        return plan, False
    old = Plan.from_dict(read_json(path))
    if {**old.to_dict(), "baselines": []} != {**plan.to_dict(), "baselines": []}:
        raise UsageError(f"{root}: holds an ablation with other options ({old.table}, {old.seeds} seeds, "
                         f"budget {old.budget}); use another --out, or --force to start again")
    merged = Plan(**{**plan.to_dict(), "columns": plan.columns,
                     "baselines": list(dict.fromkeys(old.baselines + plan.baselines))})
    return merged, merged.to_dict() == old.to_dict()


def save_plan(root: Path, plan: Plan) -> Plan:
    """Store the plan (see check_plan); returns the plan the folder now holds."""
    merged, stored = check_plan(root, plan)
    if not stored:
        root.mkdir(parents=True, exist_ok=True)
        atomic_write_json(root / MANIFEST, merged.to_dict())
    return merged


def load_ablation(root: Path) -> tuple[Plan, AblationSpec, list[Cell]]:
    plan = load_plan(root)
    spec = load_spec(plan.table)
    return plan, spec, build_cells(plan, spec, root)


def describe_failures(failed: list[str]) -> str:
    return f"{len(failed)} cell(s) failed: {', '.join(failed[:5])}" + (" ..." if len(failed) > 5 else "")


def dump_plan(cells: list[Cell], prepare: list[str], prepared: bool, stream=None, runtime: list[str] = ()) -> None:
    stream = stream or sys.stdout
    for line in plan_lines(cells, prepare, prepared, runtime):
        stream.write(json.dumps(line) + "\n")
