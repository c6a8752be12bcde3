"""Checkpoints: safetensors for tensors, JSON for everything else. Nothing is ever unpickled.

A stage checkpoint is a folder `RUN/<stage>/` holding model.safetensors, optimizer.safetensors
and state.json; it is written beside its final place and renamed in, so a crash leaves the
previous checkpoint (or none), never a half-written one.

Tensors are written from the CPU and read onto the CPU; loading copies them into wherever the
model and the optimizer live, so a checkpoint written on a GPU loads on a CPU and back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from arpctl.util.errors import ArpctlError
from arpctl.util.fieldtypes import describe, fits
from arpctl.util.fsutil import atomic_dir, read_json


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state as flat tensors + a JSON skeleton (param groups, scalar state)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, pstate in sd["state"].items():
        for key, value in pstate.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().to("cpu", copy=True).contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], skeleton: dict) -> None:
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        pid, key = name.split(".", 1)
        state.setdefault(int(pid), {})[key] = value
    for pid, values in skeleton["scalars"].items():
        state.setdefault(int(pid), {}).update(values)
    opt.load_state_dict({"state": state, "param_groups": skeleton["param_groups"]})


def save_stage(folder: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None,
               state: dict, save_rng: bool = True, rng: dict[str, torch.Tensor] | None = None,
               live: dict[str, torch.Tensor] | None = None) -> None:
    """Write model + optimizer + RNG states + state.json into `folder`, replacing any older one atomically.

    The RNG state is what makes a resumed run end with the same weights as an uninterrupted one;
    `rng` names the states to keep (default: this process's torch CPU RNG as "torch"). With a
    weight average, `model` holds the averaged weights and `live` the training weights, which a
    resumed run goes on from (live.safetensors).
    """
    with atomic_dir(folder, force=True) as tmp:
        weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
        _write_tensors(weights, tmp / "model.safetensors", folder)
        if live is not None:
            _write_tensors(live, tmp / LIVE, folder)
        meta = dict(state)
        if optimizer is not None:
            tensors, skeleton = _flatten_optimizer(optimizer)
            _write_tensors(tensors, tmp / "optimizer.safetensors", folder)
            meta["optimizer"] = skeleton
        if save_rng:
            _write_tensors(rng or {"torch": torch.get_rng_state()}, tmp / "rng.safetensors", folder)
        (tmp / "state.json").write_text(json.dumps(meta, indent=1))


def _write_tensors(tensors: dict[str, torch.Tensor], path: Path, folder: Path) -> None:
    try:
        save_file(tensors, str(path))
    except Exception as err:  # safetensors' own error type, a full disk included
        raise ArpctlError(f"{folder / path.name}: cannot write ({_first_line(err)})") from None


def _read_tensors(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ArpctlError(f"{path}: missing (is this a finished stage of an arpctl run?)")
    try:
        return load_file(str(path), device="cpu")  # the model's load_state_dict copies to its device
    except Exception as err:  # safetensors raises its own error types on corrupt files
        raise ArpctlError(f"{path}: not a readable safetensors file ({_first_line(err)})") from None


def _first_line(err: BaseException) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


LIVE = "live.safetensors"


def load_live_weights(folder: Path) -> dict[str, torch.Tensor]:
    """The training weights saved beside a stage's averaged ones (see `save_stage`)."""
    return _read_tensors(Path(folder) / LIVE)


def load_weights(folder: Path, model: torch.nn.Module, strict: bool = True) -> None:
    path = Path(folder) / "model.safetensors"
    weights = _read_tensors(path)
    try:
        missing, unexpected = model.load_state_dict(weights, strict=False)
    except RuntimeError as err:  # a tensor of another shape: the config no longer matches the weights
        raise ArpctlError(f"{path}: weights do not fit the model described by the run's config.json "
                          f"({_first_line(err).rstrip(':.')})") from None
    if strict and (missing or unexpected):
        raise ArpctlError(f"{path}: weights do not fit the model (missing {missing[:3]}, "
                          f"unexpected {unexpected[:3]}); was the run made with other options?")


def load_stage(folder: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None) -> dict:
    """Restore a stage checkpoint in place; returns its state.json (without the optimizer skeleton).

    The optimizer's moments move to its parameters' device (torch's load_state_dict does that).
    The RNG states stay untouched: only a resumed trainer restores them (`restore_rng`).
    """
    folder = Path(folder)
    load_weights(folder, model)
    state = _read_state(folder / "state.json")
    skeleton = state.pop("optimizer", None)
    if optimizer is not None and skeleton is not None:
        path = folder / "optimizer.safetensors"
        tensors = _read_tensors(path)
        try:
            _restore_optimizer(optimizer, tensors, skeleton)
        except (KeyError, ValueError, TypeError, AttributeError, RuntimeError) as err:
            raise ArpctlError(f"{path}: does not fit the model's optimizer ({_first_line(err)})") from None
    return state


# state.json fields every reader relies on
STATE_FIELDS = {"epoch": int, "step": int, "done": bool}


def _read_state(path: Path) -> dict:
    state = read_json(path)
    if not isinstance(state, dict):
        raise ArpctlError(f"{path}: expected a JSON object")
    for key, kind in STATE_FIELDS.items():
        if key not in state:
            raise ArpctlError(f"{path}: field '{key}' missing")
        value = state[key]
        if not fits(value, kind) or (kind is int and value < 0):
            raise ArpctlError(f"{path}: field '{key}': expected {describe(kind)}"
                              f"{' >= 0' if kind is int else ''}, got {value!r}")
    return state


def restore_rng(folder: Path, rank: int, device: torch.device) -> None:
    """Set this process's torch RNG (and its GPU's) to the states saved with the stage for `rank`.

    One process saved "torch"; a data-parallel run "torch.rank<r>" (and "cuda.rank<r>") per rank."""
    rng = load_rng(folder)
    try:
        mine = rng.get(f"torch.rank{rank}", rng.get("torch"))
        if mine is not None:
            torch.set_rng_state(mine)
        if device.type == "cuda" and f"cuda.rank{rank}" in rng:
            torch.cuda.set_rng_state(rng[f"cuda.rank{rank}"], device)
    except (TypeError, RuntimeError) as err:
        raise ArpctlError(f"{folder / 'rng.safetensors'}: not a torch RNG state ({_first_line(err)})") from None


def load_rng(folder: Path) -> dict[str, torch.Tensor]:
    """The RNG states saved with a stage checkpoint ({} for none)."""
    path = Path(folder) / "rng.safetensors"
    return _read_tensors(path) if path.is_file() else {}


def stage_state(folder: Path) -> dict | None:
    """state.json of a stage checkpoint (checked), or None when there is none yet."""
    path = Path(folder) / "state.json"
    if not path.is_file():
        return None
    state = _read_state(path)
    state.pop("optimizer", None)
    return state
