"""LeRobot ``EnvConfig``\\ s for the package's tasks: ``--env.type=maniskill`` and ``--env.type=gymnasium_robotics``.

Importing this module registers them (LeRobot's plugin import of ``lerobot_policy_dmpo`` does), so with this
package installed::

    lerobot-eval --policy.path=CKPT --env.type=maniskill --env.task=PickCube-v1 --eval.n_episodes=50
    lerobot-eval --policy.path=CKPT --env.type=gymnasium_robotics --env.task=FetchPickAndPlace-v4

Observation keys are the ones ``dmpo-record`` writes: the env's ``agent_pos`` becomes
``observation.state`` and ``pixels/<camera>`` becomes ``observation.images.<camera>`` (LeRobot's
``preprocess_observation``), so a policy trained on recorded data evaluates as is, provided the
env is built like the data was recorded (same ``--env.obs_type`` and ``--env.image_size``).

Feature check: LeRobot only compares camera *names* between a policy and an env. A ``dmpo``
checkpoint's preprocessor starts with :class:`~lerobot_dmpo.processor_dmpo.DMPOInputCheckStep`, which
refuses an observation that lacks a policy input or has another shape, with a
:class:`FeatureMismatchError` that names the key, both shapes and the flag to change, on the first
observation (any env, any caller of the preprocessor). For any policy, before an env is built,
:meth:`TaskEnvConfig.check_policy_features` compares every input and output feature (action size
included) with what this env provides, with hints that know the env's flags.

Damaged checkpoint: with ``--policy.path=DIR`` on the command line, parsing ``--env.type=maniskill`` or
``gymnasium_robotics`` first checks ``DIR/config.json`` and stops with one line naming it when it is missing or
not valid JSON (LeRobot's own loader, which runs after the env config is parsed, fails with a traceback).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, ClassVar

from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import env_to_policy_features
from lerobot.processor import PolicyProcessorPipeline
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from ..processor_dmpo import FeatureMismatchError
from .tasks import OBS_TYPES, TASKS, TaskSpec, get_task, gym_id, list_tasks, register_gym_ids

logger = logging.getLogger(__name__)
register_gym_ids()


@dataclass
class TaskEnvConfig(EnvConfig):
    """Common part of the ``maniskill`` and ``gymnasium_robotics`` env configs.

    Args:
        task: task name, one of the suite's tasks (``dmpo-record --list_tasks=true``).
        fps: control frequency; ``None`` = the task's (it is the simulator's, changing it has no effect
            on the dynamics, only on what LeRobot reports).
        episode_length: time limit of one evaluation episode; ``None`` = the task's default.
        obs_type: ``"state"`` (``observation.state``) or ``"pixels_agent_pos"`` (adds
            ``observation.images.<camera>`` for every camera of the task).
        image_size: side of the square camera images (``pixels_agent_pos``); must match the data the
            policy was trained on.
        render_mode: ``"rgb_array"`` lets ``lerobot-eval`` save videos (``null`` turns rendering off; the
            videos are then small black frames, LeRobot 0.7 always writes them).
        render_size: side of the rendered video frames (state observations).
        video_episodes: episodes per sub-env whose video frames are rendered (state observations;
            ``lerobot-eval`` writes videos of its first 10 episodes, later ones get black frames for free).
        state_as_env_state: also give the state as ``observation.environment_state`` (a copy), for
            policies that need one besides ``observation.state``, e.g. LeRobot's ``diffusion`` on
            state-only data (train it on a dataset with that feature added, see the README).
    """

    suite: ClassVar[str] = ""

    task: str | None = None
    fps: int | None = None
    episode_length: int | None = None
    obs_type: str = "state"
    image_size: int = 64
    render_mode: str | None = "rgb_array"
    render_size: int = 256
    video_episodes: int = 10
    state_as_env_state: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _check_policy_path_arg()
        if self.task is None:
            raise ValueError(f"--env.task is required for --env.type={self.suite}; known tasks: "
                             f"{', '.join(list_tasks(self.suite))}")
        spec = get_task(self.task, suite=self.suite)  # unknown task: error listing the suite's tasks
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"--env.obs_type={self.obs_type!r} is not supported; choose one of {list(OBS_TYPES)}")
        if self.obs_type == "pixels_agent_pos" and not spec.cameras:
            raise ValueError(f"task {spec.name} has no cameras; use --env.obs_type=state")
        if int(self.image_size) <= 0 or int(self.render_size) <= 0:
            raise ValueError(f"--env.image_size and --env.render_size must be positive, got "
                             f"{self.image_size} and {self.render_size}")
        if self.render_mode not in (None, "rgb_array"):
            raise ValueError(f"--env.render_mode={self.render_mode!r} is not supported; use rgb_array or null")
        if self.episode_length is not None and int(self.episode_length) < 1:
            raise ValueError(f"--env.episode_length must be >= 1 (or null for the task's {spec.max_episode_steps})")
        if self.fps is None:
            self.fps = spec.fps
        elif self.fps != spec.fps:
            logger.warning("--env.fps=%s differs from %s's control frequency %s Hz; the simulator runs at "
                           "%s Hz regardless", self.fps, spec.name, spec.fps, spec.fps)
        self.features = self._task_features(spec)
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "environment_state": OBS_ENV_STATE}
        self.features_map.update({f"pixels/{cam}": f"{OBS_IMAGES}.{cam}" for cam in spec.cameras})

    # ------------------------------------------------------------------ features
    @property
    def spec(self) -> TaskSpec:
        return get_task(self.task, suite=self.suite)

    @property
    def cameras(self) -> tuple[str, ...]:
        """Cameras this env returns (empty with ``obs_type="state"``)."""
        return self.spec.cameras if self.obs_type == "pixels_agent_pos" else ()

    def _task_features(self, spec: TaskSpec) -> dict[str, PolicyFeature]:
        feats = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(spec.action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(spec.state_dim,)),
        }
        if self.state_as_env_state:
            feats["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(spec.state_dim,))
        if self.obs_type == "pixels_agent_pos":
            for cam in spec.cameras:
                feats[f"pixels/{cam}"] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
                )
        return feats

    @property
    def gym_kwargs(self) -> dict:
        return {
            "obs_type": self.obs_type,
            "image_size": self.image_size,
            "render_mode": self.render_mode,
            "max_episode_steps": self.episode_length,
            "render_size": self.render_size,
            "video_episodes": self.video_episodes,
            "state_as_env_state": self.state_as_env_state,
        }

    # ------------------------------------------------------------------ envs
    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's description of the simulator: its ``gym`` integration builds every sub-env with
        ``gym.make("lerobot_dmpo/<task>", **gym_kwargs)`` (registered when :mod:`lerobot_dmpo` is imported,
        also inside LeRobot's env worker processes) and runs them in a ``LocalVectorEnv`` (no autoreset: a
        finished sub-env stays finished until the next reset)."""
        return {
            "type": "gym",
            "task": self.task,
            "fps": self.fps,
            "control_mode": "delta",
            "semantics": f"{self.type}-delta-v1",
            # `instruction` is set as the built env's `task_description` (gymnasium wrappers do not forward it)
            "kwargs": {"gym_id": gym_id(self.task), "gym_kwargs": self.gym_kwargs,
                       "disable_env_checker": self.disable_env_checker, "instruction": self.spec.description},
        }

    def get_env_processors(self):
        """Identity pipelines (the envs already speak LeRobot's conventions)."""
        return PolicyProcessorPipeline(steps=[]), PolicyProcessorPipeline(steps=[])

    # ------------------------------------------------------------------ policy / env feature check
    def check_policy_features(self, policy_cfg: PreTrainedConfig, rename_map: dict[str, str] | None = None) -> None:
        """Raise :class:`FeatureMismatchError` if ``policy_cfg`` cannot run on this env as configured.

        Every policy input must be provided with the same shape (after ``rename_map``, LeRobot's
        ``--rename_map``, env key -> policy key) and the action shapes must agree. Cameras the env
        renders but the policy ignores only cost time (a warning).
        """
        inputs = dict(policy_cfg.input_features or {})
        outputs = dict(policy_cfg.output_features or {})
        if not inputs and not outputs:
            return  # a policy built from scratch takes its features from the env
        rename_map = rename_map or {}
        provided = {rename_map.get(k, k): ft for k, ft in env_to_policy_features(self).items()}
        where = f"--env.type={self.type} --env.task={self.task} (obs_type={self.obs_type!r})"
        spec = self.spec
        problems: list[str] = []
        for key, ft in {**inputs, **outputs}.items():
            want = tuple(ft.shape)
            got_ft = provided.get(key)
            if got_ft is None:
                problems.append(f"`{key}`: the policy expects shape {want}, the env does not provide it. "
                                f"{self._missing_hint(key, ft, spec, policy_cfg)}")
            elif tuple(got_ft.shape) != want:
                problems.append(f"`{key}`: the policy expects shape {want}, the env gives {tuple(got_ft.shape)}. "
                                f"{self._shape_hint(ft, tuple(got_ft.shape), spec, policy_cfg)}")
        if problems:
            path = getattr(policy_cfg, "pretrained_path", None)
            who = f"policy {path}" if path else f"the {getattr(policy_cfg, 'type', '')} policy"
            raise FeatureMismatchError(
                f"{who} does not match the environment {where}:\n  - " + "\n  - ".join(problems)
            )
        unused = sorted(k for k, ft in provided.items() if ft.type is FeatureType.VISUAL and k not in inputs)
        if unused:
            logger.warning("the env renders %s but the policy does not use them; --env.obs_type=state is faster",
                           unused)

    def _missing_hint(self, key: str, ft: PolicyFeature, spec: TaskSpec, policy_cfg: PreTrainedConfig) -> str:
        if ft.type is FeatureType.VISUAL and key.startswith(f"{OBS_IMAGES}."):
            cam = key[len(OBS_IMAGES) + 1:]
            size = ft.shape[-1] if len(ft.shape) == 3 and ft.shape[-1] == ft.shape[-2] else None
            if cam in spec.cameras and self.obs_type != "pixels_agent_pos":
                return ("Evaluate with camera images: --env.obs_type=pixels_agent_pos"
                        + (f" --env.image_size={size}" if size else "") + ".")
            first = spec.cameras[0] if spec.cameras else "CAMERA"
            return (f"{spec.name} has cameras {list(spec.cameras)}, none named `{cam}`: the policy was trained "
                    f"on another task{_fitting_tasks(policy_cfg)}; or feed it one of these cameras with "
                    f"--rename_map='{{\"{OBS_IMAGES}.{first}\": \"{key}\"}}'.")
        return (f"This env provides {sorted(env_to_policy_features(self))}: evaluate the policy on the task it "
                f"was trained on{_fitting_tasks(policy_cfg)}, or retrain it on data of {spec.name} "
                f"(dmpo-record --task={spec.name}).")

    def _shape_hint(self, ft: PolicyFeature, got: tuple, spec: TaskSpec, policy_cfg: PreTrainedConfig) -> str:
        want = tuple(ft.shape)
        if ft.type is FeatureType.VISUAL and len(want) == 3 and len(got) == 3 and want[0] == got[0]:
            if want[1] == want[2]:
                return f"Evaluate with --env.image_size={want[1]} (the image size of the policy's training data)."
            return f"The policy expects non-square {want[1]}x{want[2]} images; these envs render square ones."
        return (f"The policy was trained on a different task or state layout: evaluate it on its own task"
                f"{_fitting_tasks(policy_cfg)}, or retrain it on data recorded from {spec.name} "
                f"(dmpo-record --task={spec.name}).")


def _check_policy_path_arg() -> None:
    """Under a LeRobot CLI (``lerobot-eval``, ``lerobot-train``) given ``--policy.path=DIR``: exit with one line
    naming ``DIR/config.json`` when it is missing, unreadable or not a JSON object.

    LeRobot parses ``--env.*`` (this config) before it loads ``--policy.path``, and its loader fails on a
    damaged ``config.json`` with a traceback through draccus that names no file. This check runs first, with
    the same path LeRobot reads (``lerobot.configs.parser.get_path_arg``, the command line or a
    ``--config_path`` file); without ``--policy.path`` (an env config built in Python) or for a Hub id it
    does nothing. ``SystemExit`` rather than ``ValueError``: draccus turns the latter into a traceback."""
    import json  # noqa: PLC0415
    import sys  # noqa: PLC0415
    from pathlib import Path  # noqa: PLC0415

    from lerobot.configs import parser  # noqa: PLC0415

    try:
        arg = parser.get_path_arg("policy")
    except Exception:  # noqa: BLE001  (an unparsable command line is LeRobot's to report)
        return
    if not arg or not Path(arg).expanduser().is_dir():
        return  # no checkpoint folder: a Hub id, or a missing path LeRobot reports itself
    prog = Path(sys.argv[0]).name or "lerobot"
    folder = Path(arg).expanduser()
    cfg_file = folder / "config.json"
    if not cfg_file.is_file():
        raise SystemExit(f"{prog}: error: {folder} has no config.json: --policy.path takes a LeRobot "
                         "`pretrained_model/` folder (e.g. OUTPUT_DIR/checkpoints/last/pretrained_model) or a Hub id")
    try:
        data = json.loads(cfg_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        what = "cannot be read" if isinstance(e, OSError) else "is not valid JSON"
        raise SystemExit(f"{prog}: error: {cfg_file} {what} ({e}); the checkpoint is damaged: copy it again "
                         "or pass another --policy.path (e.g. an earlier OUTPUT_DIR/checkpoints/<step>/pretrained_model)"
                         ) from None
    if not isinstance(data, dict):
        raise SystemExit(f"{prog}: error: {cfg_file} is not a JSON object (it holds a {type(data).__name__}); "
                         "the checkpoint is damaged: copy it again or pass another --policy.path")


def _fitting_tasks(policy_cfg: PreTrainedConfig) -> str:
    """`` (tasks whose state/action sizes fit: ...)`` for an error message, or ``""``."""
    state = (policy_cfg.input_features or {}).get(OBS_STATE)
    action = (policy_cfg.output_features or {}).get(ACTION)
    list_tasks()  # loads every suite into TASKS
    fits = sorted(
        (s for s in TASKS.values()
         if (state is None or (s.state_dim,) == tuple(state.shape))
         and (action is None or (s.action_dim,) == tuple(action.shape))),
        key=lambda s: s.name,
    )
    if not fits or (state is None and action is None):
        return ""
    return " (tasks whose state/action sizes fit: " + "; ".join(
        f"--env.type={s.suite} --env.task={s.name}" for s in fits) + ")"


@EnvConfig.register_subclass("maniskill")
@dataclass
class ManiSkillEnvConfig(TaskEnvConfig):
    """ManiSkill3 tasks on CPU (``PickCube-v1``, ``StackCube-v1``, ``PegInsertionSide-v1``)."""

    suite: ClassVar[str] = "maniskill"
    task: str | None = "PickCube-v1"


@EnvConfig.register_subclass("gymnasium_robotics")
@dataclass
class GymRoboticsEnvConfig(TaskEnvConfig):
    """gymnasium-robotics Fetch tasks (``FetchPickAndPlace-v4``, ``FetchReach-v4``)."""

    suite: ClassVar[str] = "gymnasium_robotics"
    task: str | None = "FetchPickAndPlace-v4"
