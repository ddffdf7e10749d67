"""Atomic, keep-last-N checkpoints in ``RUN_DIR/checkpoints``.

A checkpoint is written to a temporary file in the same directory, fsynced, then
``os.replace``d into place, so a crash leaves either the old set or the new one, never half a
file under a checkpoint name. Loading uses ``torch.load(weights_only=True)``; a truncated or
foreign file is refused with a message and the next older one is tried.
"""

from __future__ import annotations

import pickle
import re
import sys
import zipfile
from pathlib import Path

import torch

from common.atomic import atomic_write

FORMAT = "mmgail-checkpoint-v1"
_NAME = re.compile(r"^ckpt_(\d{8,})\.pt$")
_TMP_PREFIX = ".tmp_"


class CheckpointError(RuntimeError):
    pass


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_name(iteration: int) -> str:
    """The file name of the checkpoint of ``iteration`` (at least 8 digits)."""
    return f"ckpt_{iteration:08d}.pt"


def checkpoint_iteration(path: Path) -> int | None:
    """The iteration a checkpoint file name stands for; None if it is not one."""
    m = _NAME.match(Path(path).name)
    return int(m.group(1)) if m else None


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint files, oldest first (by iteration in the name)."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    found = [(it, p) for p in d.iterdir() if (it := checkpoint_iteration(p)) is not None]
    return [p for _, p in sorted(found)]


def remove_stray_temp_files(run_dir: str | Path) -> list[Path]:
    """Delete the temporary files a crash in the middle of :func:`save_checkpoint` leaves behind
    (they never carry a checkpoint name, so nothing reads them); returns what was removed."""
    d = checkpoint_dir(run_dir)
    if not d.is_dir():
        return []
    stray = [p for p in d.iterdir() if p.name.startswith(_TMP_PREFIX) and p.is_file()]
    for p in stray:
        p.unlink(missing_ok=True)
    return stray


def _prune(run_dir: str | Path, keep: int, newest: Path) -> None:
    """Keep the ``keep`` newest READABLE checkpoints (``newest``, just written, among them); an
    unreadable file is never counted and never deleted (it may be all that is left of a run)."""
    kept = 0
    for p in reversed(list_checkpoints(run_dir)):
        if p != newest:
            try:
                read_checkpoint(p)
            except CheckpointError:
                continue
        kept += 1
        if kept > keep:
            p.unlink(missing_ok=True)


def save_checkpoint(run_dir: str | Path, iteration: int, payload: dict, *, keep: int) -> Path:
    if keep < 1:
        raise ValueError(f"keep={keep} must be >= 1")
    if iteration < 0:
        raise ValueError(f"iteration={iteration} must be >= 0")
    d = checkpoint_dir(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    final = d / checkpoint_name(iteration)
    data = {**payload, "format": FORMAT, "iteration": int(iteration)}
    atomic_write(final, lambda fh: torch.save(data, fh), tmp_prefix=f"{_TMP_PREFIX}{final.name}.")
    _prune(run_dir, keep, final)
    return final


def _why_unreadable(path: Path, exc: Exception) -> str:
    """One line for what torch.load refused (its own messages run to ten lines), from the file."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
        complete_zip = zipfile.is_zipfile(path)
    except OSError as e:
        return f"cannot be read ({e.strerror or type(e).__name__})"
    if not head:
        return "empty (truncated: a write that never finished?)"
    if head == b"PK\x03\x04" and not complete_zip:
        return "truncated (the archive ends before its directory)"
    if complete_zip and (isinstance(exc, pickle.UnpicklingError) or "Weights only" in str(exc)):
        return "not a plain weights file (it holds code or Python objects; checkpoints load with weights_only)"
    if not complete_zip:
        return "not a checkpoint (not a torch archive)"
    first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else ""
    return f"not a readable checkpoint ({type(exc).__name__}{': ' + first if first else ''})"


def read_checkpoint(path: Path) -> dict:
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupt, a pickle with code, or not a torch file at all
        raise CheckpointError(f"{path}: {_why_unreadable(path, exc)}") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mmgail checkpoint (format {data.get('format') if isinstance(data, dict) else type(data).__name__!r})")
    return data


def load_latest(run_dir: str | Path, *, warn=lambda msg: print(msg, file=sys.stderr)) -> tuple[Path, dict]:
    """The newest checkpoint that reads back; older ones are tried when a newer one is broken."""
    paths = list_checkpoints(run_dir)
    if not paths:
        raise CheckpointError(f"{run_dir}: no checkpoints in {checkpoint_dir(run_dir)}")
    errors = []
    for p in reversed(paths):
        try:
            data = read_checkpoint(p)
        except CheckpointError as exc:
            errors.append(str(exc))
            continue
        for e in errors:        # said once each, and only when an older checkpoint is used instead
            warn(f"warning: skipping checkpoint {e}")
        return p, data
    more = f"; {len(errors) - 1} older one(s) refused too" if len(errors) > 1 else ""
    raise CheckpointError(f"no usable checkpoint in {run_dir}: {errors[0]}{more}")


