"""What every command shares: one rich console, one error handler, output locks, one progress helper."""

from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, TypeVar

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..errors import CslposeError

console = Console()
err_console = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])
T = TypeVar("T")


#: The running command's held locks: (the stack that releases them, their paths).
_locks: contextvars.ContextVar[tuple[contextlib.ExitStack, set]] = contextvars.ContextVar("cslpose_locks")


def handle_errors(func: F) -> F:
    """Turn the project's errors, and any OSError (a full disk, a folder without permission), into
    one red line on stderr and exit code 1 (no traceback); release the command's output locks
    (:func:`hold_lock`) however it ends."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            with contextlib.ExitStack() as locks:
                token = _locks.set((locks, set()))
                try:
                    return func(*args, **kwargs)
                finally:
                    _locks.reset(token)
        except CslposeError as err:
            err_console.print(f"[bold red]error:[/] {err}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except OSError as err:
            err_console.print(f"[bold red]error:[/] {_os_error_line(err)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err_console.print("[bold red]interrupted[/] (rerun the same command to resume)")
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _os_error_line(err: OSError) -> str:
    from ..fileio import disk_full, write_error

    where = err.filename if err.filename is not None else "an output"
    return str(write_error(where, err)) if disk_full(err) else f"{where}: {err.strerror or err}"


def main_process() -> bool:
    """False in the ranks other than 0 of a torchrun job (they write and report nothing)."""
    return int(os.environ.get("RANK", "0")) == 0


def hold_lock(lock_path: Path, what: str) -> None:
    """Take the lock of an output (``fileio.output_lock``) until the command ends; a second process
    on the same output stops at once with a one-line error. Only the main process of a torchrun
    job (RANK 0) locks: the other ranks write nothing."""
    from ..fileio import output_lock

    stack, held = _locks.get()
    key = os.path.abspath(lock_path)
    if main_process() and key not in held:
        stack.enter_context(output_lock(lock_path, what))
        held.add(key)


def shard_tag(shard: tuple[int, int] | None) -> str:
    """What tells one shard's lock file from another's (the shards of a split run side by side)."""
    return "" if shard is None or shard == (1, 1) else f".shard{shard[0]}of{shard[1]}"


def warn(message: str) -> None:
    """Print a one-line warning on stderr."""
    err_console.print(f"[yellow]warning:[/] {message}", highlight=False, soft_wrap=True)


def warn_skips(lines: list[str], more: str = "more", limit: int = 10) -> None:
    """A warning per skipped item for the first ``limit`` ``lines``, then "... and N {more}"."""
    for line in lines[:limit]:
        warn(line)
    if len(lines) > limit:
        warn(f"... and {len(lines) - limit} {more}")


def progress_bars() -> Progress:
    """A rich Progress on stderr with the suite's columns (hidden when stderr is not a terminal)."""
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn(), TimeRemainingColumn()]
    return Progress(*columns, console=err_console, transient=False, disable=not sys.stderr.isatty())


def track(items: Iterable[T], description: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a rich progress bar on stderr (hidden when stderr is not a terminal)."""
    with progress_bars() as progress:
        yield from progress.track(items, total=total, description=description)
