"""What every headless run (an experiment, a calibration) does with its output folder and its
processes: files written atomically, a folder checked before any work, tasks fanned out to
spawned processes that end with the parent."""

from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, Protocol, Self, TypeVar

from app.learner.compute import exit_with_parent

__all__ = ["write_atomic", "in_processes", "RecordedSpec", "check_output_dir"]

T = TypeVar("T")
R = TypeVar("R")


def write_atomic(path: Path, text: str) -> None:
    """``text`` as the whole of ``path``: a reader sees the old file or the new, never half."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def in_processes(worker: Callable[[T], R], tasks: Sequence[T], jobs: int) -> Iterator[R]:
    """``worker(task)`` of every task, here (``jobs`` <= 1, in order) or in ``jobs`` spawned
    processes (as they finish) that end with this one, even when it is SIGKILLed. ``worker``
    must be a module-level function (it is pickled by name)."""
    if jobs <= 1:
        for task in tasks:
            yield worker(task)
        return
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=exit_with_parent,
                             initargs=(os.getpid(),)) as pool:
        for fut in as_completed([pool.submit(worker, t) for t in tasks]):
            yield fut.result()


class RecordedSpec(Protocol):
    """What :func:`check_output_dir` records in a folder: an experiment's spec, a
    calibration's."""

    def to_dict(self) -> dict[str, Any]: ...

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self: ...


def check_output_dir(out: Path, spec: RecordedSpec, meta_name: str = "experiment.json") -> None:
    """Refuse an unwritable DIR, or one holding a different experiment, before any work.
    ``spec``: any dataclass with ``to_dict`` / ``from_dict`` (a calibration's too), recorded
    in ``DIR/meta_name``."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".tpq-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ValueError(f"output directory {str(out)!r} is not writable: {exc.strerror}") from None
    meta = out / meta_name
    if meta.exists():
        old = json.loads(meta.read_text())
        try:  # through the spec, so that a field missing from the folder's file has its default
            same = type(spec).from_dict(old) == spec
        except TypeError:
            same = False
        if not same:
            raise ValueError(
                f"{str(out)!r} holds a different experiment ({old}); use another --out to start anew"
            )
    else:
        write_atomic(meta, json.dumps(spec.to_dict(), indent=2))
