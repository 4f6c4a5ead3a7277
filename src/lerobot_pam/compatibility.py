"""Is this checkpoint being run where it belongs? Its robot's features, its control rate, LeRobot.

- :func:`require_matching_features`: a checkpoint loaded for an env or robot with other action or
  state shapes names both sides, instead of failing deep inside ``load_state_dict``.
- :class:`ObservationShapeCheckStep`: the same check where a robot is first known, at its first
  observation: ``lerobot-rollout`` loads the policy from its own config.json before the robot
  connects, so only the observation can tell (a preprocessor step before normalization, whose
  broadcast error would name nothing).
- :func:`require_matching_rate`: a checkpoint records the fps of its training data
  (``PamConfig.training_fps``); running it at another rate is an error naming both rates and the
  flag, or with ``--policy.allow_rate_mismatch=true`` a loud warning.
- :func:`require_supported_lerobot` (from :mod:`lerobot_pam.seams`): the fast reader and the
  run-context seams use LeRobot internals of the versions in ``SUPPORTED_LEROBOT``; another version
  is refused by ``lerobot-pam-train`` and the policy server at start-up and by every frame seam when
  it is read, and warned about when the plugin is imported.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import ProcessorStep, ProcessorStepRegistry

from lerobot_pam.run_context import control_rate
from lerobot_pam.seams import (  # noqa: F401  (the version gate is the seams' own, re-exported)
    MAKE_POLICY_RENAME_SEAM,
    MAKE_POLICY_SEAM,
    SUPPORTED_LEROBOT,
    caller_local,
    require_supported_lerobot,
)


def saved_features(pretrained_dir: str | Path) -> dict[str, tuple[int, ...]] | None:
    """Feature name -> shape, from a checkpoint folder's config.json (None where there is none)."""
    path = Path(pretrained_dir) / "config.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    features = {**saved.get("input_features", {}), **saved.get("output_features", {})}
    return {name: tuple(feature.get("shape", ())) for name, feature in features.items()}


def env_features() -> dict[str, tuple[int, ...]]:
    """Feature name -> shape of the env lerobot-eval is loading the policy for (after --rename_map), or {}.

    Cameras are left out: an env renders at its own size and the policy resizes (`resize_shape`).
    """
    env_cfg = caller_local(MAKE_POLICY_SEAM)
    if env_cfg is None:
        return {}
    from lerobot.configs.types import FeatureType
    from lerobot.envs import env_to_policy_features

    rename = caller_local(MAKE_POLICY_RENAME_SEAM) or {}
    features = env_to_policy_features(env_cfg).items()
    return {
        rename.get(name, name): tuple(f.shape) for name, f in features if f.type is not FeatureType.VISUAL
    }


def require_matching_features(pretrained_dir: str | Path, config: Any) -> None:
    """Raise if `config`'s features (set from the env) or the env's own differ in shape from the checkpoint's.

    lerobot-eval knows its env when it loads the policy; lerobot-rollout does not know its robot then
    (the config is the checkpoint's own), so a robot is checked at its first observation
    (:class:`ObservationShapeCheckStep`)."""
    saved = saved_features(pretrained_dir)
    if saved is None:
        return
    current = {
        name: tuple(f.shape) for name, f in {**config.input_features, **config.output_features}.items()
    }
    current.update(env_features())
    differ = {
        name: (saved[name], current[name])
        for name in saved.keys() & current.keys()
        if saved[name] != current[name]
    }
    if not differ:
        return
    listing = "; ".join(
        f"{name}: checkpoint {want}, here {got}" for name, (want, got) in sorted(differ.items())
    )
    raise ValueError(
        f"The PAM checkpoint {pretrained_dir} was trained for another robot or env: {listing}. Run it on the "
        "env whose features it was trained on (its config.json lists them), e.g. --env.type/--env.task for "
        "lerobot-eval."
    )


def require_matching_rate(config: Any) -> None:
    """Raise (or warn, with allow_rate_mismatch) if the caller runs the policy at another fps than it trained at."""
    trained = getattr(config, "training_fps", None)
    rate = control_rate(trained)
    if trained is None or rate is None or abs(rate.fps - trained) < 1e-6:
        return
    message = (
        f"This PAM checkpoint was trained on data recorded at {trained:g} fps, and {rate.where} runs it at "
        f"{rate.fps:g} fps: every action would span a different time than it was trained for (the shipped "
        f"5 fps TransferCube PAM succeeded in 94% of episodes at 5 fps and in 1 of 20 at 50 fps). Run it at {trained:g} fps "
        f"({rate.flag})"
    )
    if getattr(config, "allow_rate_mismatch", False):
        logging.getLogger("lerobot_pam").warning(
            f"{message}. Running anyway: --policy.allow_rate_mismatch=true."
        )
        return
    raise ValueError(f"{message}, or pass --policy.allow_rate_mismatch=true to run it anyway.")


def observation_shape_mismatches(
    shapes: dict[str, list[int]], observation: dict[str, Any]
) -> dict[str, tuple[tuple[int, ...], tuple[int, ...]]]:
    """Feature -> (trained shape, observed shape) for each observation feature whose shape differs.

    `shapes` holds the trained shape per feature; the observation's leading (batch, time) dimensions
    are ignored. Cameras (3 dims) compare channels only: the policy resizes frames of any size.
    Features absent from `observation` are left to require_observation_features, which names them.
    """
    differ = {}
    for name, trained in shapes.items():
        value = observation.get(name)
        if value is None or not hasattr(value, "shape"):
            continue
        trained, observed = tuple(trained), tuple(value.shape[value.ndim - len(trained) :])
        camera = len(trained) == 3  # (C, H, W): channels only
        if (observed[:1] != trained[:1]) if camera else (observed != trained):
            differ[name] = (trained, observed)
    return differ


@ProcessorStepRegistry.register("pam_observation_check")
@dataclass
class ObservationShapeCheckStep(ProcessorStep):
    """Raises, naming each feature, its trained shape and names and the observed shape, when an
    observation does not fit the checkpoint (another robot, another env). Runs on every batch before
    normalization; it holds no state beyond the trained shapes."""

    shapes: dict[str, list[int]] = field(default_factory=dict)  # observation feature -> trained shape
    state_key: str = "observation.state"
    state_names: list[str] | None = None  # the trained state's names, for the message

    @classmethod
    def for_config(cls, config: Any) -> ObservationShapeCheckStep:
        shapes = {
            name: list(feature.shape)
            for name, feature in config.input_features.items()
            if feature.type is not FeatureType.VISUAL or len(feature.shape) == 3
        }
        return cls(shapes, config.sketch_state_key, config.sketch_state_names)

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        differ = observation_shape_mismatches(self.shapes, transition.get(TransitionKey.OBSERVATION) or {})
        if differ:
            raise ValueError(self.message(differ))
        return transition

    def message(self, differ: dict[str, tuple[tuple[int, ...], tuple[int, ...]]]) -> str:
        listing = []
        for name, (trained, got) in sorted(differ.items()):
            names = f" ({', '.join(self.state_names)})" if name == self.state_key and self.state_names else ""
            what = "channels " if len(trained) == 3 else ""
            listing.append(f"{name}: trained on {what}{trained}{names}, observed {got}")
        return (
            f"This PAM checkpoint was trained for another robot or env: {'; '.join(listing)}. Run it on the "
            "robot or env whose features it was trained on (its config.json lists them), map renamed features "
            "with --rename_map, or train on this robot's data (--dataset.repo_id/root)."
        )

    def get_config(self) -> dict[str, Any]:
        return {"shapes": self.shapes, "state_key": self.state_key, "state_names": self.state_names}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
