"""`arpctl ablate`: options -> a plan -> data -> cells -> the table (and pictures)."""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

from arpctl.ablate.cells import (BUDGET_FLAGS, Cell, Column, Plan, build_cells, check_plan, describe_failures,
                                 dump_plan, load_ablation, run_cells, save_plan, table_of)
from arpctl.ablate.specs import check_baselines, list_specs, load_spec
from arpctl.util.errors import ArpctlError, UsageError
from arpctl.util.options import check_at_least, check_image_size
from arpctl.util.outpath import ABLATION, check_not_an_input, check_writable, is_free

log = logging.getLogger("arpctl")


def _options(args: argparse.Namespace) -> list[str]:
    """Flags every cell's `arpctl train` gets; a budget override replaces the budget's value (cells._train_args)."""
    options = ["--preset", args.preset] if args.preset else []
    for key, flag in BUDGET_FLAGS.items():
        value = getattr(args, key)
        if value is not None:
            options += [flag, str(value)]
    for assignment in args.set:
        options += ["--set", assignment]
    return options


def _runtime(args: argparse.Namespace) -> list[str]:
    """Flags that choose where cells compute, not what they learn: kept out of the plan."""
    runtime = []
    if args.device:
        from arpctl.config import check_device_name

        check_device_name(args.device)
        runtime += ["--device", args.device]
    if args.eval_workers is not None:
        check_at_least("--eval-workers", args.eval_workers, 0)
        runtime += ["--eval-workers", str(args.eval_workers)]
    return runtime


def _emit_target(args: argparse.Namespace) -> Path | None:
    if not args.emit:
        return None
    kind, folder = args.emit
    if kind != "slurm":
        raise UsageError(f"--emit: expected `--emit slurm DIR`, got {kind!r}")
    if args.plan:
        raise UsageError("--emit and --plan: choose one")
    return Path(folder)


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


def _prepare_command(args: argparse.Namespace, force: bool | None = None) -> list[str]:
    """The `arpctl ablate` line that writes this ablation's folder and collects its demos (plan wave 0).

    `force`: whether it starts the ablation again (default: as --force was given)."""
    force = args.force if force is None else force
    source = ["--dataset", *(str(Path(d).resolve()) for d in args.dataset)] if args.dataset else ["--task", *args.task]
    return ["arpctl", "ablate", args.table, *source, "--out", str(args.out), "--seeds", str(args.seeds),
            "--budget", args.budget, *_options(args), "--episodes", str(args.episodes),
            "--image-size", str(args.image_size), *(["--offline"] if args.offline else []),
            *(f"--baseline={name}" for name in args.baseline), *(["--force"] if force else []),
            "--prepare", "--no-progress"]


def _to_collect(columns: list[Column], args: argparse.Namespace) -> list[Column]:
    return [c for c in columns if args.task and not Path(c.dataset, "meta", "info.json").is_file()]


class _TrainArgumentParser(argparse.ArgumentParser):
    """`arpctl train`'s own options; a flag it refuses is a usage error here, not an exit."""

    def error(self, message: str):
        raise UsageError(message)


def check_cell_options(cells: list[Cell]) -> None:
    """Each cell's `arpctl train` line, parsed and built into a config as `arpctl train` does it,
    so a bad option stops the ablation before any demo or cell runs."""
    from arpctl.train.options import add_arguments, build_config

    parser = _TrainArgumentParser(prog="arpctl train", add_help=False)
    add_arguments(parser)
    for cell in cells:
        try:
            build_config(parser.parse_args(cell.train_command()[2:]))  # without "arpctl train"
        except ArpctlError as err:
            raise UsageError(f"cell {cell.id}: {err}") from None


def _check_folder(root: Path, force: bool) -> None:
    """--out is an ablation folder (reused, or replaced with --force), or free."""
    check_writable(root)
    if not is_free(root) and not ABLATION.written_by_arpctl(root):
        raise ArpctlError(f"{root}: exists and is not an arpctl ablation folder (no {ABLATION.marker}); "
                          f"use another --out" + (" (--force replaces only ablation folders)" if force else ""))


def _collect(columns: list[Column], args: argparse.Namespace) -> None:
    from arpctl.sources.metaworld import collect_metaworld

    for column in _to_collect(columns, args):
        log.info("collecting %d scripted demos of %s", args.episodes, column.name)
        collect_metaworld([column.name], args.episodes, column.dataset, seed=0, image_size=args.image_size,
                          progress=not args.no_progress)


def print_table(plan: Plan, spec, cells, fmt: str) -> None:
    """The table; in markdown also each row's difference to its column's best, with its 95% interval
    (what the daggers stand for). The other formats carry the intervals themselves."""
    from arpctl.ablate.tables import differences, render

    table = table_of(plan, spec, cells)
    text = render(table, fmt).rstrip("\n") + "\n"
    if fmt == "markdown":
        text += "\n" + "\n".join(differences(table)) + "\n"
    sys.stdout.write(text)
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
    for option, value in (("--seeds", args.seeds), ("--jobs", args.jobs), ("--episodes", args.episodes)):
        check_at_least(option, value, 1)
    check_image_size("--image-size", args.image_size)
    if args.plan and args.prepare:
        raise UsageError("--plan and --prepare conflict: --plan runs nothing, --prepare writes the folder")
    if args.emit and args.prepare:
        raise UsageError("--emit and --prepare conflict: --emit writes only the scripts, whose first job prepares")
    if args.table.endswith(".toml"):
        args.table = str(Path(args.table).resolve())  # cells reload the spec from the manifest
    spec = load_spec(args.table)
    baselines = check_baselines([*spec.baselines, *args.baseline], "--baseline")
    root = Path(args.out)
    runtime = _runtime(args)
    emit = _emit_target(args)
    # every check that can refuse comes before anything is written, collected or deleted
    if args.device and not args.plan and emit is None:
        from arpctl.train.devices import resolve_device

        resolve_device(args.device)  # here, not in every cell: CUDA asked for and absent is one line
    check_not_an_input(root, args.dataset or [])
    if emit is not None:  # --force replaces DIR: it may not be, hold or lie inside the ablation or its data
        check_not_an_input(emit, [root, *(args.dataset or [])], option="--emit slurm")
    _check_folder(root, args.force)
    columns = _columns(args, root)
    plan = Plan(args.table, columns, args.seeds, args.budget, _options(args), baselines)
    stored = False
    if not args.force or emit is not None:  # --force starts again: what the folder holds does not count
        plan, stored = check_plan(root, plan)
    cells = build_cells(plan, spec, root)
    check_cell_options(cells)
    prepared = stored and not _to_collect(columns, args)
    if args.plan:  # runs nothing: the first printed line (--prepare) writes the folder and collects
        dump_plan(cells, _prepare_command(args), prepared, runtime=runtime)
        return 0
    if emit is not None:  # writes only DIR: its first job (--prepare) writes the folder and collects
        from arpctl.ablate.slurm import emit_slurm

        prepare = None if prepared else _prepare_command(args, force=False)  # --force: replace DIR, no more
        summary = emit_slurm(cells, emit, f"arpctl-{spec.name}", prepare, runtime, force=args.force)
        print(summary["submit"])
        log.info("%s: waves %s (%d cell(s) already finished); submit with %s", summary["dir"],
                 summary["waves"], summary["finished"], summary["submit"])
        return 0
    if args.force and not is_free(root):
        log.info("%s: --force: deleting the ablation to start again", root)
        shutil.rmtree(root)
    plan = save_plan(root, plan)
    _collect(columns, args)
    if args.prepare:
        log.info("%s: prepared (%d cells planned)", root, len(cells))
        return 0
    failed = run_cells(cells, args.jobs, progress=not args.no_progress, runtime=runtime)
    print_table(plan, spec, cells, args.format)
    if args.plot:
        plot_ablation(root, plan, spec, cells)
    if failed:
        raise ArpctlError(f"{root}: {describe_failures(failed)}; rerun the same command to retry them")
    return 0
