"""The model card a ``dmpo`` checkpoint carries on the Hub, checked offline.

LeRobot's own publishing function (``publish_trained_model``, what ``lerobot-train
--policy.repo_id=...`` calls) runs for real; only the two network calls of ``huggingface_hub.HfApi``
(``create_repo``, ``upload_folder``) are replaced by a recorder that keeps what would be uploaded, and
the card's metadata check (``RepoCard.validate``, a request to the Hub) by a no-op.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torchrl_ext.testing import tiny_dmpo_policy

torch.set_num_threads(1)


@pytest.fixture
def hub(tmp_path, monkeypatch):
    """Record every folder LeRobot would upload: ``{commit message: copy of the folder}``."""
    import huggingface_hub

    uploads: dict[str, Path] = {}
    count = iter(range(100))

    def create_repo(self, repo_id, **kw):
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, *, repo_id, folder_path, commit_message, **kw):
        dest = tmp_path / "uploads" / f"{next(count):02d}"
        shutil.copytree(folder_path, dest)
        uploads[commit_message] = dest
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://hub.invalid/{repo_id}"))

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", create_repo)
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, repo_type=None: None)
    return uploads


def _train_cfg(policy_cfg, dataset_root: Path):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    return TrainPipelineConfig(dataset=DatasetConfig(repo_id="local/pick", root=str(dataset_root)),
                               policy=policy_cfg, steps=10, batch_size=4)


def test_pushed_dmpo_checkpoint_carries_install_line_and_commands(tmp_path, hub):
    from lerobot.common.train_utils import publish_trained_model

    import lerobot_policy_dmpo  # noqa: F401  (the plugin import installs the card section)

    root = tmp_path / "pick"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "dmpo_record.json").write_text(json.dumps({"task": "PickCube-v1", "suite": "maniskill"}))
    policy, pre, post = tiny_dmpo_policy(42, 4, repo_id="someone/dmpo_pick", push_to_hub=True)
    publish_trained_model(_train_cfg(policy.config, root), policy, pre, post, dataset_meta=None)

    card_commit = hub["Upload model card and train config"]
    card = (card_commit / "someone/dmpo_pick" / "README.md").read_text() if (
        card_commit / "someone/dmpo_pick").exists() else (card_commit / "README.md").read_text()
    assert "pip install lerobot_policy_dmpo" in card
    assert ("lerobot-eval --policy.path=someone/dmpo_pick --env.type=maniskill --env.task=PickCube-v1 "
            "--eval.n_episodes=100") in card
    assert "dmpo-finetune --algo=dmpo --checkpoint=someone/dmpo_pick --task=PickCube-v1" in card
    assert "one network evaluation" in card and "`observation.state` (42,)" in card and "`action` (4,)" in card
    assert "library_name: lerobot" in card and "- dmpo" in card  # LeRobot's own card metadata is kept
    assert card.index("pip install lerobot_policy_dmpo") < card.index("## Model Details")  # read first
    # the model commit holds what `lerobot-eval --policy.path=someone/dmpo_pick` loads
    model_commit = hub["Upload policy"]
    assert {"config.json", "model.safetensors"} <= {p.name for p in model_commit.rglob("*")}


def test_card_without_a_recorded_task_has_placeholders_and_other_policies_are_untouched(hub):
    from lerobot.common.train_utils import generate_model_card
    from lerobot.policies.act.configuration_act import ACTConfig

    import lerobot_policy_dmpo  # noqa: F401

    policy, _, _ = tiny_dmpo_policy(4, 2, repo_id="someone/dmpo_x", generator="diffusion",
                                    num_inference_steps=10)
    card = generate_model_card(policy.config).text
    assert "--env.type=<maniskill | gymnasium_robotics> --env.task=<task>" in card
    assert "dmpo-finetune --algo=dppo --checkpoint=someone/dmpo_x --task=<task>" in card
    assert "DDPM generator" in card and "10 network evaluations" in card
    act = ACTConfig(repo_id="someone/act")
    original = generate_model_card.__wrapped__(act).text
    assert generate_model_card(act).text == original and "lerobot_policy_dmpo" not in original
