"""The command line of every trainer: draccus options, resume with the saved options, one-line errors,
and a progress bar that keeps to its total.

Light on purpose (no torch at import): ``--help`` and option errors answer in about a second.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

__all__ = ["USER_ERRORS", "cli_main", "lazy_exports", "one_line", "parse_config", "progress_bar"]

# What a user's mistake raises before or while a run starts (a bad value, a missing or damaged file,
# a folder that already holds a run): reported as one line with exit status 2. Set DMPO_TRACEBACK=1
# to see the traceback instead.
USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, KeyError, FileNotFoundError, FileExistsError,
                                                NotADirectoryError)


def one_line(err: BaseException) -> str:
    """The message of ``err`` (or of the error draccus wrapped) on one line."""
    from draccus.utils import ParsingError

    cause = err.__cause__ if isinstance(err, ParsingError) and err.__cause__ is not None else err
    text = cause.args[0] if isinstance(cause, KeyError) and cause.args else str(cause)
    return " ".join(str(text).split())


def _where(config_cls, args: list[str]):
    """``resume`` and ``output_dir`` as draccus itself reads them from ``args`` (every spelling of a
    boolean it accepts, ``--resume yes`` or ``--resume=on`` alike), the other options left alone."""
    from draccus.argparsing import ArgumentParser

    defaults = {f.name: f.default for f in dataclasses.fields(config_cls)}
    locator = dataclasses.make_dataclass("RunLocation", [("resume", bool, False),
                                                         ("output_dir", str, defaults["output_dir"])])
    where, _ = ArgumentParser(config_class=locator).parse_known_args(args)
    return where


def parse_config(config_cls, argv: list[str] | None, *, saved_name: str):
    """``config_cls`` from ``argv`` (default ``sys.argv[1:]``). With ``--resume=true`` the options the run
    saved (``<output_dir>/<saved_name>``) are the defaults and the command line overrides them."""
    import draccus

    args = list(sys.argv[1:] if argv is None else argv)
    config_path = None
    if "-h" not in args and "--help" not in args:
        where = _where(config_cls, args)
        if where.resume:
            saved = Path(where.output_dir) / saved_name
            if not saved.is_file():
                raise FileNotFoundError(f"--resume=true but {saved} does not exist; nothing to resume in "
                                        f"{where.output_dir} (pass the --output_dir of the run to continue)")
            config_path = str(saved)
    return draccus.parse(config_cls, config_path=config_path, args=args)


def lazy_exports(package: str, names: dict[str, str]) -> Callable[[str], Any]:
    """A module ``__getattr__`` (PEP 562) serving ``names`` (``{name: submodule}``) from the submodules of
    ``package`` on first use, so that importing the package loads no torch."""
    import importlib

    def __getattr__(name: str) -> Any:
        if name in names:
            return getattr(importlib.import_module(f".{names[name]}", package), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__


def cli_main(prog: str, config_cls, run: Callable[[Any], dict[str, Any]] | str, argv: list[str] | None, *,
             saved_name: str) -> int:
    """Parse, run, print the summary as JSON; a user's mistake is one line on stderr and exit status 2.

    ``run``: the trainer's ``run(cfg)``, or the name of the module that defines it, imported only once the
    options are checked (that is where torch and the simulators load)."""
    import importlib

    from draccus.utils import ParsingError

    try:
        cfg = parse_config(config_cls, argv, saved_name=saved_name)
        if isinstance(run, str):
            run = importlib.import_module(run).run
        summary = run(cfg)
    except (*USER_ERRORS, ParsingError) as e:
        if os.environ.get("DMPO_TRACEBACK"):
            raise
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; checkpoints/last holds the last complete checkpoint (--resume=true "
              "continues from it)", file=sys.stderr)
        return 130
    print(json.dumps(summary, indent=2))
    return 0


class _Bar:
    """A tqdm bar whose count never passes its total (a run may overshoot its budget by part of a batch)."""

    def __init__(self, bar):
        self._bar = bar

    def advance(self, n: int) -> None:
        self._bar.update(max(0, min(n, self._bar.total - self._bar.n)))

    def __getattr__(self, name: str):
        return getattr(self._bar, name)


@contextlib.contextmanager
def progress_bar(*, total: int, initial: int, desc: str, unit: str, enabled: bool) -> Iterator[_Bar]:
    """A progress bar for a training loop; TorchRL's log lines are printed above it, not inside it."""
    import logging

    from tqdm.auto import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    bar = tqdm(total=total, initial=min(initial, total), unit=unit, disable=not enabled, dynamic_ncols=True,
               desc=desc)
    try:
        with logging_redirect_tqdm(loggers=[logging.getLogger("torchrl")]):
            yield _Bar(bar)
    finally:
        bar.close()
