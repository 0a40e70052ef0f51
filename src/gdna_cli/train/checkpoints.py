"""Checkpoints of a training run: what they hold, writing them atomically, reading and validating them, resuming.

``RUN/checkpoint.pt`` is written atomically every few minutes and at the end; ``--resume``
continues bit-exactly: sample randomness derives from (seed, epoch, index) and the checkpoint
keeps the position within the epoch, the RNG states and the weight average.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from pathlib import Path

import torch

from gdna_cli.config import Config
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, load_torch_state

CHECKPOINT_VERSION = 3  # 2: two optimizer groups (networks, latent codes); 3: the shared feature grid
CHECKPOINT_NAME = "checkpoint.pt"


def checkpoint_state(config: Config, model: torch.nn.Module, optimizer: torch.optim.Optimizer, *, step: int, epoch: int,
                     position: int, seconds: float, ids: list, noise: torch.Generator, average=None) -> dict:
    """Everything a resume needs: config, weights, optimiser, counters, scan ids, RNG states and the weight average."""
    return {
        "kind": "gdna-checkpoint", "version": CHECKPOINT_VERSION, "config": config.to_dict(),
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step, "epoch": epoch,
        "position": position, "seconds": seconds, "ids": ids,
        "rng": {"torch": torch.get_rng_state(), "warp": noise.get_state()},
        **({"average": average.state_dict()} if average is not None else {}),
    }


def save_checkpoint(path: Path, state: dict) -> None:
    """Write a checkpoint atomically (a kill leaves the previous one whole)."""
    with atomic_output(path) as tmp:
        torch.save(state, tmp)


def load_checkpoint(path: Path) -> dict:
    """Read a checkpoint safely; one-line GdnaError if it is missing, corrupt or foreign."""
    if not path.exists():
        raise GdnaError(f"{path}: no checkpoint to resume from")
    state = load_torch_state(path, "checkpoint")
    if not isinstance(state, dict) or state.get("kind") != "gdna-checkpoint" or state.get("version") != CHECKPOINT_VERSION:
        raise GdnaError(f"{path}: not a gdna-cli checkpoint (or from another version)")
    problem = checkpoint_problem(state)
    if problem:
        raise GdnaError(f"{path}: damaged checkpoint ({problem}); nothing of the run was changed")
    return state


def _is_count(value, least: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def _tensor_dict(value) -> bool:
    return isinstance(value, dict) and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in value.items())


def checkpoint_problem(state: dict) -> str | None:
    """What is wrong with a checkpoint's fields (types, ranges), or None. Shapes are checked on restore."""
    import math

    for key in ("step", "epoch"):
        if not _is_count(state.get(key)):
            return f"{key} must be a count >= 0, got {state.get(key)!r}"
    if not _is_count(state.get("position"), least=-1):
        return f"position must be an index >= -1, got {state.get('position')!r}"
    seconds = state.get("seconds")
    if not isinstance(seconds, (int, float)) or not math.isfinite(seconds) or seconds < 0:
        return f"seconds must be a finite time >= 0, got {seconds!r}"
    ids = state.get("ids")
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        return "ids must be a list of scan ids"
    if not isinstance(state.get("config"), dict):
        return "config is missing"
    if not _tensor_dict(state.get("model")):
        return "model must be a state dict of tensors"
    optimizer = state.get("optimizer")
    if not isinstance(optimizer, dict) or not {"state", "param_groups"} <= optimizer.keys():
        return "optimizer state is missing"
    rng = state.get("rng")
    if not isinstance(rng, dict) or not all(isinstance(rng.get(k), torch.Tensor) for k in ("torch", "warp")):
        return "rng must hold the torch and warp generator states"
    if "average" in state and not _tensor_dict(state["average"]):
        return "average must be a state dict of tensors"
    return None


def open_run(out_dir: Path, config: Config, resume: bool) -> dict | None:
    """The checkpoint to resume (None for a fresh run), checked against the config.

    One-line GdnaError when resuming with another config, or when a fresh run would overwrite a run.
    """
    path = out_dir / CHECKPOINT_NAME
    state = load_checkpoint(path) if resume else None
    if state is not None and _fixed_fields(state["config"]) != _fixed_fields(config.to_dict()):
        raise GdnaError(f"{path}: was trained with another config; resume with the same --config "
                        f"(only train.{' and train.'.join(SCHEDULE_KEYS)} may change)")
    if not resume and path.exists():
        raise GdnaError(f"{out_dir}: holds a run already; pass --resume to continue it or choose another --out")
    return state


SCHEDULE_KEYS = ("max_steps", "lr_decay_steps")  # a resumed run may be lengthened or shortened


def _fixed_fields(config: dict) -> dict:
    """What a resume must keep: the config dict without the detail stage's table (stage one does not read it,
    and checkpoints written before the table existed have none) and without the schedule's length."""
    fixed = {k: v for k, v in config.items() if k != "detail"}
    fixed["train"] = {k: v for k, v in fixed.get("train", {}).items() if k not in SCHEDULE_KEYS}
    return fixed


def schedule_changes(state: dict | None, config: Config) -> list[str]:
    """Lines naming each schedule length a resumed run changes, e.g. ``train.lr_decay_steps 4500 -> 2400``."""
    if state is None:
        return []
    old = state["config"].get("train", {})
    new = config.to_dict()["train"]
    return [f"train.{k} {old.get(k)} -> {new[k]}" for k in SCHEDULE_KEYS if old.get(k) != new[k]]


def check_scans(state: dict | None, ids: list, path: Path, data_dir: Path) -> None:
    """One-line GdnaError when the checkpoint at ``path`` was trained on other scans than ``ids``."""
    if state is not None and state["ids"] != ids:
        raise GdnaError(f"{path}: was trained on other scans than {data_dir}")


def restore(state: dict, model: torch.nn.Module, optimizer: torch.optim.Optimizer,
            path: Path | str = CHECKPOINT_NAME) -> tuple[int, int, int, float]:
    """Load the weights, the optimiser and the global torch RNG; returns (step, epoch, position, seconds).

    A checkpoint whose tensors or optimiser do not fit the model is a one-line GdnaError naming ``path``;
    nothing else of the run is touched before this.
    """
    with fitting(path):
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"]["torch"])
    return state["step"], state["epoch"], state["position"], state["seconds"]


@contextlib.contextmanager
def fitting(path: Path | str):
    """Loading a checkpoint's states into the run's objects: a misfit is a one-line GdnaError naming ``path``."""
    try:
        yield
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        text = str(exc).strip()
        first = text.splitlines()[0][:120] if text else type(exc).__name__
        raise GdnaError(f"{path}: checkpoint does not fit this model and data ({first})") from None


def tidy_resumed_run(out_dir: Path, log_path: Path, step: int) -> None:
    """Before resuming at ``step``: drop the log lines after it and the temp files of writes a kill interrupted."""
    truncate_log(log_path, step)
    for stale in out_dir.glob(".*.tmp"):
        stale.unlink(missing_ok=True)


def truncate_log(path: Path, step: int) -> None:
    """Drop the log lines of steps after ``step`` (the resumed checkpoint's): a killed run logged them, a resumed one redoes them.

    A last line cut short by the kill is dropped too.
    """
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("step", 0) <= step:
            kept.append(line)
    with atomic_output(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer, in state-dict order (ranks of a DDP run must agree)."""
    h = hashlib.sha256()
    for name, value in module.state_dict().items():
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()
