"""`arpctl ablate`: options -> a plan -> data -> cells -> the table (and pictures)."""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

from arpctl.ablate.cells import (Column, Plan, build_cells, describe_failures, dump_plan, load_ablation,
                             run_cells, save_plan, table_of)
from arpctl.ablate.specs import check_baselines, list_specs, load_spec
from arpctl.util.errors import ArpctlError, UsageError

log = logging.getLogger("arpctl")


def _options(args: argparse.Namespace) -> list[str]:
    """Flags every cell's `arpctl train` gets on top of the budget's (later flags win)."""
    options = []
    for flag in ("tokenizer_epochs", "policy_epochs", "eval_every", "eval_episodes"):
        value = getattr(args, flag)
        if value is not None:
            options += [f"--{flag.replace('_', '-')}", str(value)]
    for assignment in args.set:
        options += ["--set", assignment]
    return options


def _simulator_task(dataset: Path, offline: bool) -> str:
    """The Meta-World task of a single-task dataset collected there, else "" (score offline)."""
    from arpctl.data.reader import load_info, read_tasks
    from arpctl.envs.metaworld import is_metaworld_task

    load_info(dataset)  # a clear error for a folder that is not a dataset
    tasks = read_tasks(dataset)
    return tasks[0] if not offline and len(tasks) == 1 and is_metaworld_task(tasks[0]) else ""


def _columns(args: argparse.Namespace, root: Path) -> list[Column]:
    if args.dataset:
        columns = []
        for path in map(Path, args.dataset):
            columns.append(Column(path.name, str(path.resolve()), _simulator_task(path, args.offline)))
        if len({c.name for c in columns}) != len(columns):
            raise UsageError("--dataset: two datasets share a folder name; the table needs distinct names")
        return columns
    if args.task:
        from arpctl.envs.metaworld import check_task

        for task in args.task:
            check_task(task)
        return [Column(task, str((root / "data" / task).resolve()), "" if args.offline else task)
                for task in args.task]
    raise UsageError("ablate: give --dataset D... or --task T...")


def _collect(columns: list[Column], args: argparse.Namespace) -> None:
    from arpctl.sources.metaworld import collect_metaworld

    for column in columns:
        if not Path(column.dataset, "meta", "info.json").is_file():
            log.info("collecting %d scripted demos of %s", args.episodes, column.name)
            collect_metaworld([column.name], args.episodes, column.dataset, seed=0, image_size=args.image_size,
                              progress=not args.no_progress)


def print_table(plan: Plan, spec, cells, fmt: str) -> None:
    from arpctl.ablate.tables import render

    sys.stdout.write(render(table_of(plan, spec, cells), fmt).rstrip("\n") + "\n")
    sys.stdout.flush()


def print_differences(root: Path) -> None:
    """Each row's difference to its column's best, with its 95% interval (what the daggers stand for)."""
    from arpctl.ablate.tables import differences

    plan, spec, cells = load_ablation(root)
    sys.stdout.write("\n" + "\n".join(differences(table_of(plan, spec, cells))) + "\n")
    sys.stdout.flush()


def plot_ablation(root: Path, plan: Plan, spec, cells) -> None:
    from arpctl.ablate.cells import cell_finished
    from arpctl.train.curves import plot_training_curves

    finished = {c.id: c.folder for c in cells if cell_finished(c)}
    if not finished:
        log.warning("%s: no finished cells to plot", root)
        return
    plot_training_curves(finished, root / "curves.png")
    log.info("training curves: %s", root / "curves.png")
    if spec.name == "core":
        from arpctl.ablate.figures import plot_core_tsne

        plot_core_tsne(root, cells)


def ablate_from_args(args: argparse.Namespace) -> int:
    if args.table == "table":
        if not args.folder:
            raise UsageError("ablate table: give the ablation folder, e.g. `arpctl ablate table abl/core`")
        if args.baseline:
            raise UsageError("ablate table: --baseline adds cells; give it when running the ablation")
        plan, spec, cells = load_ablation(Path(args.folder))
        print_table(plan, spec, cells, args.format)
        if args.plot:
            plot_ablation(Path(args.folder), plan, spec, cells)
        return 0
    if args.table not in list_specs() and not args.table.endswith(".toml"):
        raise UsageError(f"unknown ablation table {args.table!r} (expected one of {', '.join(list_specs())}, "
                         "a spec file ending in .toml, or table)")
    if args.folder:
        raise UsageError(f"ablate {args.table}: unexpected argument {args.folder!r}")
    if not args.out:
        raise UsageError(f"ablate {args.table}: --out DIR is required")
    if args.seeds < 1 or args.jobs < 1:
        raise UsageError("--seeds and --jobs must be at least 1")
    if args.table.endswith(".toml"):
        args.table = str(Path(args.table).resolve())  # cells reload the spec from the manifest
    spec = load_spec(args.table)
    baselines = check_baselines([*spec.baselines, *args.baseline], "--baseline")
    root = Path(args.out)
    if args.force and root.exists() and not args.plan:
        shutil.rmtree(root)
    columns = _columns(args, root)
    plan = save_plan(root, Plan(args.table, columns, args.seeds, args.budget, _options(args), baselines))
    cells = build_cells(plan, spec, root)
    if args.task:
        _collect(columns, args)  # with --plan too: the printed commands train on these datasets
    if args.plan:
        dump_plan(cells)
        return 0
    failed = run_cells(cells, args.jobs, progress=not args.no_progress)
    print_table(plan, spec, cells, args.format)
    if args.plot:
        plot_ablation(root, plan, spec, cells)
    if failed:
        raise ArpctlError(f"{root}: {describe_failures(failed)}; rerun the same command to retry them")
    return 0
