"""Checkpoints: safetensors for tensors, JSON for everything else. Nothing is ever unpickled.

A stage checkpoint is a folder `RUN/<stage>/` holding model.safetensors, optimizer.safetensors
and state.json; it is written beside its final place and renamed in, so a crash leaves the
previous checkpoint (or none), never a half-written one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from arpctl.util.errors import ArpctlError
from arpctl.util.fsutil import atomic_dir, read_json


def _flatten_optimizer(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state as flat tensors + a JSON skeleton (param groups, scalar state)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, pstate in sd["state"].items():
        for key, value in pstate.items():
            if torch.is_tensor(value):
                tensors[f"{pid}.{key}"] = value.detach().clone().contiguous()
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
               state: dict, save_rng: bool = True) -> None:
    """Write model + optimizer + torch RNG + state.json into `folder`, replacing any older one atomically.

    The RNG state is what makes a resumed run end with the same weights as an uninterrupted one.
    """
    with atomic_dir(folder, force=True) as tmp:
        weights = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
        save_file(weights, str(tmp / "model.safetensors"))
        meta = dict(state)
        if optimizer is not None:
            tensors, skeleton = _flatten_optimizer(optimizer)
            save_file(tensors, str(tmp / "optimizer.safetensors"))
            meta["optimizer"] = skeleton
        if save_rng:
            save_file({"torch": torch.get_rng_state()}, str(tmp / "rng.safetensors"))
        (tmp / "state.json").write_text(json.dumps(meta, indent=1))


def load_weights(folder: Path, model: torch.nn.Module, strict: bool = True) -> None:
    path = Path(folder) / "model.safetensors"
    if not path.is_file():
        raise ArpctlError(f"{path}: missing (is this a finished stage of an arpctl run?)")
    try:
        weights = load_file(str(path))
    except Exception as err:  # safetensors raises its own error types on corrupt files
        raise ArpctlError(f"{path}: not a readable safetensors file ({err})") from None
    missing, unexpected = model.load_state_dict(weights, strict=False)
    if strict and (missing or unexpected):
        raise ArpctlError(f"{path}: weights do not fit the model (missing {missing[:3]}, "
                          f"unexpected {unexpected[:3]}); was the run made with other options?")


def load_stage(folder: Path, model: torch.nn.Module, optimizer: torch.optim.Optimizer | None) -> dict:
    """Restore a stage checkpoint in place; returns its state.json (without the optimizer skeleton)."""
    folder = Path(folder)
    load_weights(folder, model)
    state = read_json(folder / "state.json")
    skeleton = state.pop("optimizer", None)
    if optimizer is not None and skeleton is not None:
        _restore_optimizer(optimizer, load_file(str(folder / "optimizer.safetensors")), skeleton)
    if (folder / "rng.safetensors").is_file():
        torch.set_rng_state(load_file(str(folder / "rng.safetensors"))["torch"])
    return state


def stage_state(folder: Path) -> dict | None:
    """state.json of a stage checkpoint, or None when there is none yet."""
    path = Path(folder) / "state.json"
    if not path.is_file():
        return None
    state = read_json(path)
    state.pop("optimizer", None)
    return state
