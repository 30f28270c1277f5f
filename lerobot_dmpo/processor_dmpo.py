"""Pre/post-processing pipelines of the ``dmpo`` policy (saved with every checkpoint).

The preprocessor starts with :class:`DMPOInputCheckStep`: every observation the policy reads must be
present with the shape it was trained on, checked before anything (the normaliser included) touches
it, so a policy evaluated on the wrong env or camera stops with a :class:`FeatureMismatchError` that
names the key, both shapes and what to change, instead of a broadcasting error deep inside. It is a
processor step, so it runs wherever the checkpoint's preprocessor runs (``lerobot-eval``,
``lerobot-train``, the TorchRL envs), for any env.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import FeatureType, NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import OBS_IMAGES

from .configuration_dmpo import DMPOConfig
from .hub import install_model_card_section

__all__ = ["DMPOInputCheckStep", "FeatureMismatchError", "check_dataset_stats", "check_saved_processors",
           "make_dmpo_pre_post_processors"]

# A dmpo checkpoint LeRobot publishes always carries these processors, so wherever they can be built (the
# plugin import, LeRobot's processor factory, torchrl_ext) the Hub card gets the dmpo section
# (lerobot_dmpo.hub); importing lerobot_dmpo alone stays cheap.
install_model_card_section()


class FeatureMismatchError(ValueError):
    """A policy's input/output features do not match what the environment provides."""


@ProcessorStepRegistry.register(name="dmpo_input_check")
@dataclass
class DMPOInputCheckStep(ObservationProcessorStep):
    """Refuse an observation that lacks a policy input or has another shape than the policy's.

    ``features``: input key -> shape (``(C, H, W)`` images, ``(D,)`` vectors); the trailing dims of
    each observation tensor must equal it (any leading batch / history dims are allowed).
    ``policy``: a name for the messages (the checkpoint path, when known).
    """

    features: dict[str, list[int]] = field(default_factory=dict)
    policy: str = "the dmpo policy"

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        problems = []
        for key, shape in self.features.items():
            want = tuple(shape)
            x = observation.get(key)
            if x is None:
                problems.append(f"`{key}`: the policy expects shape {want}, the observation does not have it. "
                                f"{self._missing_hint(key, observation)}")
            elif not isinstance(x, torch.Tensor):
                problems.append(f"`{key}` is a {type(x).__name__}, not a tensor")
            elif tuple(x.shape[x.ndim - len(want):]) != want or x.ndim < len(want):
                problems.append(f"`{key}`: the policy expects shape {want}, the env gives "
                                f"{tuple(x.shape[-len(want):]) if x.ndim >= len(want) else tuple(x.shape)}. "
                                f"{self._shape_hint(key, want, x)}")
        if problems:
            raise FeatureMismatchError(
                f"{self.policy} does not match its input:\n  - " + "\n  - ".join(problems)
            )
        return observation

    def _missing_hint(self, key: str, observation: dict[str, Any]) -> str:
        have = sorted(k for k in observation if isinstance(k, str))
        if key.startswith(f"{OBS_IMAGES}."):
            return (f"The env provides {have}: evaluate with camera images (this package's envs: "
                    "--env.obs_type=pixels_agent_pos), or feed another camera with "
                    f"--rename_map='{{\"<env camera key>\": \"{key}\"}}'.")
        return f"The env provides {have}: evaluate the policy on the task it was trained on{_fitting(self.features)}."

    def _shape_hint(self, key: str, want: tuple, x: torch.Tensor) -> str:
        if key.startswith(f"{OBS_IMAGES}.") and len(want) == 3 and x.ndim >= 3 and x.shape[-3] == want[0]:
            return f"Evaluate with --env.image_size={want[1]} (the image size of the policy's training data)."
        return (f"The policy was trained on another task or state layout: evaluate it on its own task"
                f"{_fitting(self.features)}.")

    def get_config(self) -> dict[str, Any]:
        return {"features": {k: list(v) for k, v in self.features.items()}, "policy": self.policy}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _fitting(features: dict[str, list[int]]) -> str:
    """`` (tasks whose state size fits: ...)`` from this package's task registry, or ``""``."""
    from .envs.tasks import TASKS, list_tasks

    state = features.get("observation.state")
    if state is None:
        return ""
    list_tasks()  # loads every suite into TASKS
    fits = sorted(s.name for s in TASKS.values() if (s.state_dim,) == tuple(state))
    return f" (tasks of this package whose state size fits: {', '.join(fits)})" if fits else ""


def make_dmpo_pre_post_processors(
    config: DMPOConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Rename -> check inputs -> add batch dim -> device -> normalise inputs; unnormalise actions -> cpu.

    Every feature type ``dmpo`` accepts (VISUAL, STATE, ENV, ACTION) is in the config's
    ``normalization_mapping``, so nothing passes through unnormalised by accident. The RL
    fine-tuning loop uses these same pipelines.
    """
    if dataset_stats is not None:
        check_dataset_stats(config, dataset_stats)
    s = make_default_policy_processor_steps(config, dataset_stats)
    inputs = {k: list(ft.shape) for k, ft in (config.input_features or {}).items()
              if ft.type in (FeatureType.STATE, FeatureType.ENV, FeatureType.VISUAL)}
    check = DMPOInputCheckStep(features=inputs)
    return make_policy_processor_pipelines(
        input_steps=[s.rename_observations, check, s.add_batch_dim, s.to_device, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )


_STATS_OF_MODE = {NormalizationMode.MIN_MAX: ("min", "max"), NormalizationMode.MEAN_STD: ("mean", "std"),
                  NormalizationMode.QUANTILES: ("q01", "q99"), NormalizationMode.QUANTILE10: ("q10", "q90")}


def check_dataset_stats(config: DMPOConfig, dataset_stats: dict[str, dict[str, Any]]) -> None:
    """Refuse dataset statistics that lack what a feature's normalisation needs (LeRobot's normaliser
    would pass such a feature through unnormalised, and the policy would train on raw values)."""
    for key, ft in {**(config.input_features or {}), **(config.output_features or {})}.items():
        mode = config.normalization_mapping.get(ft.type.value, NormalizationMode.IDENTITY)
        need = _STATS_OF_MODE.get(mode, ())
        have = dataset_stats.get(key) or {}
        missing = [n for n in need if n not in have]
        if missing:
            raise ValueError(
                f"the dataset statistics (the dataset's meta/stats.json) have no {missing} for `{key}`, which "
                f"the dmpo policy normalises with {mode.value}; the file is damaged or incomplete: recompute "
                "it (lerobot.datasets.compute_stats) or record the dataset again"
            )
        for n in need:
            v = torch.as_tensor(have[n], dtype=torch.float32)
            if not torch.isfinite(v).all():
                raise ValueError(f"the dataset statistics (meta/stats.json) for `{key}` hold NaN/inf in {n!r}")


_REQUIRED_STEPS = {"policy_preprocessor.json": "normalizer_processor",
                   "policy_postprocessor.json": "unnormalizer_processor"}


def check_saved_processors(folder: str | Path) -> None:
    """Check the processor files of a local ``dmpo`` checkpoint before LeRobot loads them: each JSON
    parses, keeps its (un)normaliser step, and every state file it names is a readable safetensors
    file. Raises ``ValueError`` naming the file; a folder without processor files is left to LeRobot."""
    from safetensors import SafetensorError, safe_open

    folder = Path(folder)
    for name, required in _REQUIRED_STEPS.items():
        path = folder / name
        if not path.is_file():
            continue
        try:
            spec = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{path} is not valid JSON ({e}); the checkpoint is damaged: save or download it "
                             "again") from e
        steps = spec.get("steps") if isinstance(spec, dict) else None
        if not isinstance(steps, list):
            raise ValueError(f"{path} has no list of `steps`; the checkpoint is damaged")
        names = [st.get("registry_name") for st in steps if isinstance(st, dict)]
        if required not in names:
            raise ValueError(f"{path} has no {required!r} step (its steps: {names}): the policy would see "
                             "unnormalised values; the checkpoint is damaged")
        for st in steps:
            state_file = st.get("state_file") if isinstance(st, dict) else None
            if not state_file:
                continue
            state_path = folder / state_file
            if not state_path.is_file():
                raise ValueError(f"{state_path} is missing (named by {name}); the checkpoint is incomplete")
            try:
                with safe_open(str(state_path), framework="pt") as f:
                    for k in f.keys():
                        if not torch.isfinite(f.get_tensor(k)).all():
                            raise ValueError(f"{state_path} holds NaN/inf in {k!r}; the checkpoint is damaged")
            except SafetensorError as e:
                raise ValueError(f"{state_path} is not a readable safetensors file ({e}); the checkpoint is "
                                 "damaged: save or download it again") from e
