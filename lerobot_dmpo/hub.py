"""The model card of a ``dmpo`` checkpoint pushed to the Hub.

``lerobot-train ... --policy.repo_id=<user>/<name>`` publishes a checkpoint with LeRobot's own card
(``lerobot.common.train_utils.generate_model_card``), whose text for a policy type it does not know
is one generic line. A stranger who finds the repository must learn three things from the card:
what the policy is, that LeRobot only finds the ``dmpo`` type with ``pip install
lerobot_policy_dmpo``, and how to evaluate and fine-tune it. :func:`install_model_card_section`
(run when the plugin is imported, i.e. before ``lerobot-train`` publishes anything) wraps that
function so that for ``dmpo`` configs it appends :func:`dmpo_card_section` to LeRobot's card; every
other policy type gets LeRobot's card unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["dmpo_card_section", "install_model_card_section", "recorded_task"]

_GENERATOR_TEXT = {
    "meanflow": "a MeanFlow generator: the network predicts the average velocity over a time interval, so "
                "one network evaluation turns noise into an action chunk (more steps are a sampling "
                "option, no retraining)",
    "flow_matching": "a flow-matching generator (instantaneous velocity, Euler steps)",
    "diffusion": "a DDPM generator (epsilon prediction; DDIM or DDPM sampling)",
}


def recorded_task(dataset_root: str | Path | None) -> str | None:
    """The task a dataset was recorded on by ``dmpo-record`` (``meta/dmpo_record.json``), else None."""
    if dataset_root is None:
        return None
    sidecar = Path(dataset_root) / "meta" / "dmpo_record.json"
    try:
        return str(json.loads(sidecar.read_text())["task"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def dmpo_card_section(config: Any, task: str | None = None) -> str:
    """Markdown for a ``dmpo`` checkpoint: what it is, the install line, evaluate and fine-tune commands.

    ``task``: the registry task the data came from (``PickCube-v1``, ...), for exact commands;
    without it the commands carry placeholders.
    """
    repo = config.repo_id or "<this repo id>"
    generator = getattr(config, "generator", "meanflow")
    steps = config.num_inference_steps
    if task is not None:
        from .envs.tasks import get_task

        try:
            suite = get_task(task).suite
        except (KeyError, ValueError):
            suite = None
    else:
        suite = None
    env_flags = (f"--env.type={suite} --env.task={task}" if suite
                 else "--env.type=<maniskill | gymnasium_robotics> --env.task=<task>")
    ft_task = task if suite else "<task>"
    cameras = [k for k in config.input_features if k.startswith("observation.images.")]
    inputs = ", ".join(f"`{k}` {tuple(f.shape)}" for k, f in config.input_features.items())
    algo = {"meanflow": "dmpo", "flow_matching": "fpo", "diffusion": "dppo"}[generator]
    lines = [
        "",
        "## DMPO (Dispersive MeanFlow Policy Optimization)",
        "",
        f"A `dmpo` policy: {_GENERATOR_TEXT[generator]}. It samples with {steps} network "
        f"evaluation{'s' if steps != 1 else ''} per chunk of {config.horizon} actions and executes "
        f"{config.n_action_steps} before planning again. Inputs: {inputs}"
        + (f" ({len(cameras)} camera{'s' if len(cameras) != 1 else ''})" if cameras else "")
        + f"; output: `action` {tuple(config.output_features['action'].shape)}.",
        "",
        "LeRobot finds the `dmpo` policy type only when the plugin is installed:",
        "",
        "```bash",
        "pip install lerobot_policy_dmpo",
        "```",
        "",
        "Evaluate it (held-out env seeds: start far from the seeds the demonstrations were recorded with):",
        "",
        "```bash",
        f"lerobot-eval --policy.path={repo} {env_flags} --eval.n_episodes=100 --eval.batch_size=1 --seed=1000000",
        "# the same weights with more sampling steps",
        f"lerobot-eval --policy.path={repo} --policy.num_inference_steps=4 {env_flags} --seed=1000000",
        "```",
        "",
        "Fine-tune it with PPO (TorchRL); the result is again a LeRobot checkpoint:",
        "",
        "```bash",
        f"dmpo-finetune --algo={algo} --checkpoint={repo} --task={ft_task} --output_dir=outputs/ppo",
        "```",
        "",
    ]
    return "\n".join(lines)


def install_model_card_section() -> None:
    """Wrap ``lerobot.common.train_utils.generate_model_card`` once so ``dmpo`` cards carry
    :func:`dmpo_card_section` (other policy types are left exactly as LeRobot renders them)."""
    from lerobot.common import train_utils

    original = train_utils.generate_model_card
    if getattr(original, "_dmpo_section", False):
        return

    def generate_model_card(model_cfg, cfg=None, dataset_meta=None):
        card = original(model_cfg, cfg=cfg, dataset_meta=dataset_meta)
        if getattr(model_cfg, "type", None) != "dmpo":
            return card
        root = getattr(dataset_meta, "root", None)
        if root is None and cfg is not None:
            root = getattr(cfg.dataset, "root", None)
        # text only (the metadata LeRobot validated is unchanged), before LeRobot's first section so a
        # reader sees the install line first
        section = dmpo_card_section(model_cfg, recorded_task(root))
        text = card.text
        at = text.find("\n## ")
        card.text = text.rstrip() + "\n" + section if at < 0 else text[:at] + "\n" + section + text[at:]
        return card

    generate_model_card._dmpo_section = True
    generate_model_card.__doc__ = original.__doc__
    generate_model_card.__wrapped__ = original
    train_utils.generate_model_card = generate_model_card
