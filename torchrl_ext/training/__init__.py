"""The run machinery every trainer shares (``dmpo-finetune``, ``dmpo-qlearn``): the run folder (options,
metrics, atomic checkpoints, resume, summary), held-out evaluation, the learning curve, and the command
line (resume with the saved options, one-line errors, the progress bar).

TorchRL's ``Trainer`` is not used: it drives one collector loop (``dmpo-qlearn``'s offline phase has
none) and saves its state as pickles, where these runs keep LeRobot checkpoints, an atomic ``last`` and
files that load without running code.
"""

from __future__ import annotations

from .cli import lazy_exports

_EXPORTS = {
    "RunDir": "run_dir", "load_training_state": "run_dir",
    "Deterministic": "evaluation", "actor_policies": "evaluation", "evaluate": "evaluation",
    "plot_curve": "curves",
    "USER_ERRORS": "cli", "cli_main": "cli", "lazy_exports": "cli", "one_line": "cli", "parse_config": "cli", "progress_bar": "cli",
}
__all__ = sorted(_EXPORTS)


__getattr__ = lazy_exports(__name__, _EXPORTS)  # the CLIs import this package for --help: torch only when used
