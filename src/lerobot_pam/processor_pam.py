"""PAM's processor pipelines and the sketch-target step.

Preprocessor:  rename -> add batch dim -> PAM observation check -> **PAM sketch step** -> device -> normalize
Postprocessor: unnormalize -> cpu

The sketch step runs before normalization (it needs raw configurations) and on the CPU
before the device step (the configuration table lives in host memory). For every batch it
puts into the complementary data:
  - `pam.configuration` (B, d_q): the raw current configuration q_t (sketch dims only),
  - `pam.sketch_min` / `pam.sketch_max` (M-1, d_q): the sketch normalization statistics,
and, when the batch carries the dataset's `index` (training), the sketch targets
  - `pam.sketch_target` (B, M-1, d_q): the normalized fitted coefficients z_1..z_{M-1}
of each sample's remaining configuration path to the end of its episode, computed on the fly.
Without `index` (inference) no target is computed. The normalization statistics (and the
tolerance eps the fits use) come from the training episodes only (`training_episodes`, set from
`dataset_meta.training_episodes`; None: every episode): `fit_statistics()` fits them over the
training anchors (make_pam_pre_post_processors calls it), the pipeline saves them with the
tolerance, and loading restores them without reading the dataset.

A policy whose processors lack the checkpoint's statistics would be blind (unnormalized input,
actions in the clip range), so both are errors naming the fix: an inference batch reaching a sketch
step with no statistics (neither fitted nor loaded), and `make_pam_pre_post_processors` building a
(un)normalizer without statistics for a feature it normalizes (LeRobot's `make_pre_post_processors`
without `pretrained_path` lands there; training passes `dataset_stats`).

A saved step holds no path: only `fitted_on`, the fitted dataset's size and fps. A step loaded
from a checkpoint is bound to the dataset of the training run that uses it, at its first training
batch (:meth:`PamSketchTargetStep.bind_dataset`): fine-tuning (`--policy.path` without `--resume`)
refits the statistics and the tolerance on the new training episodes, as LeRobot refits its
normalizer; resuming keeps the saved ones and checks that the dataset is the one they came from.

Under ``accelerate launch`` every rank fits the statistics itself (same data, same code) and checks
that all ranks' are bitwise the same (:mod:`lerobot_pam.ranks`); no rank waits for a broadcast.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import NormalizationMode, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    UnnormalizerProcessorStep,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

from lerobot_pam.compatibility import ObservationShapeCheckStep
from lerobot_pam.configuration_pam import PamConfig
from lerobot_pam.finite import check_training_data_finite
from lerobot_pam.joint_paths import ConfigurationTable, resolve_excluded_dims, training_anchors
from lerobot_pam.ranks import digest, require_same_on_every_rank
from lerobot_pam.run_context import entry_point, training_config
from lerobot_pam.seams import RUNTIME_DATASET_META
from lerobot_pam.sketch import BatchedSketchFitter, SketchNormalizer
from lerobot_pam.training_checks import refuse_streaming, require_known_training_episodes

SKETCH_TARGET = "pam.sketch_target"
CONFIGURATION = "pam.configuration"
SKETCH_MIN = "pam.sketch_min"
SKETCH_MAX = "pam.sketch_max"
STATS_BATCH = 4096  # anchors fitted at once when computing the normalization statistics
FINGERPRINT_KEYS = ("total_episodes", "total_frames", "fps")  # meta/info.json entries: a dataset's size
CONTENT_KEY = "configurations_sha256"  # ConfigurationTable.digest: the configurations themselves
BLIND_FIX = (
    "The processors were built without the checkpoint's statistics, so the policy would act on unnormalized "
    "input and return actions in [-1, 1] (the clip range), not the robot's units. Build them from the "
    "checkpoint: make_pre_post_processors(policy.config, pretrained_path=<checkpoint>); to train, pass "
    "dataset_stats=dataset.meta.stats."
)


def dataset_fingerprint(
    root: str | Path | None = None, meta: Any | None = None, table: ConfigurationTable | None = None
) -> dict[str, Any] | None:
    """What identifies a dataset without its path: episodes, frames and fps (from `meta` or root's
    info.json) and, given its `table`, the digest of its configurations (:data:`CONTENT_KEY`)."""
    if meta is not None and all(hasattr(meta, key) for key in FINGERPRINT_KEYS):
        fingerprint = {key: getattr(meta, key) for key in FINGERPRINT_KEYS}
    else:
        info = Path(root) / "meta" / "info.json" if root is not None else None
        if info is None or not info.is_file():
            return None
        loaded = json.loads(info.read_text())
        fingerprint = {key: loaded.get(key) for key in FINGERPRINT_KEYS}
    if table is not None:
        fingerprint[CONTENT_KEY] = table.digest()
    return fingerprint


def fingerprints_differ(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two fingerprints disagree on a key both hold (a step saved before the content digest
    holds only the size and fps, which are then all that is compared)."""
    return any(a[key] != b[key] for key in a.keys() & b.keys())


@ProcessorStepRegistry.register("pam_sketch_targets")
@dataclass
class PamSketchTargetStep(ProcessorStep):
    """Fits normalized sketch targets on the fly from each sample's dataset `index`.

    Paper: Sec. 3.2 (training targets), App. A.1-A.3.
    """

    num_control_points: int = 12
    num_phase_samples: int = 64
    parameterization: str = "arc_length"
    state_key: str = "observation.state"
    exclude_dims: list[str] | None = None
    state_names: list[str] | None = None
    dataset_root: str | None = None  # where targets are read in this process; never saved
    drop_n_last_frames: int = 0
    training_episodes: list[int] | None = None  # episodes the statistics are fitted on; None: all
    fitted_on: dict[str, Any] | None = None  # dataset_fingerprint of the data the statistics come from

    _table: ConfigurationTable | None = field(default=None, init=False, repr=False)
    _normalizer: SketchNormalizer | None = field(default=None, init=False, repr=False)
    _eps: float | None = field(
        default=None, init=False, repr=False
    )  # the fits' tolerance, saved with the stats
    _bound: bool = field(
        default=False, init=False, repr=False
    )  # dataset fitted on / bound to in this process

    def __post_init__(self):
        self._fitter = BatchedSketchFitter(
            self.num_control_points, self.num_phase_samples, self.parameterization
        )
        self._sketch_dims: list[int] | None = None

    # ------------------------------------------------------------------ data

    def configuration_table(self) -> ConfigurationTable:
        """The dataset's configuration columns, read from parquet on the first call and kept."""
        if self._table is None:
            if self.dataset_root is None:
                raise ValueError(
                    "The PAM sketch step got a training batch (with `index`) but knows no dataset to read "
                    "configurations from. Train through lerobot-train (which sets the dataset) or set "
                    "--policy.sketch_dataset_root=<LeRobotDataset root>."
                )
            self._table = ConfigurationTable.from_dataset(
                self.dataset_root, self.state_key, self.exclude_dims, self.state_names, self.training_episodes
            )
        return self._table

    def fit_statistics(self) -> SketchNormalizer:
        """Fit the tolerance and the normalizer's min/max over the training anchors' sketches (reads the dataset).

        Paper: App. A.3 (normalization over the training-sampler anchors), App. C.2 (validation episodes excluded).
        """
        table = self.configuration_table()
        self._eps = table.eps
        anchors = training_anchors(table, self.drop_n_last_frames)
        if len(anchors) == 0:
            raise ValueError(
                f"No training anchors: every training episode has at most drop_n_last_frames={self.drop_n_last_frames} "
                "frames. Lower --policy.drop_n_last_frames or train on longer episodes."
            )
        self._normalizer = SketchNormalizer.from_targets(self.fit_anchors(anchors))
        self.fitted_on = dataset_fingerprint(self.dataset_root, table=table)
        self._bound = True
        return self._normalizer

    def bind_dataset(
        self, meta: Any, config: PamConfig | None = None, refit: bool = True, run: Any | None = None
    ) -> None:
        """Read targets from the dataset of `meta` (its `training_episodes`, None: all) from now on.

        `refit` (fine-tuning): fit the tolerance and statistics on its training episodes, after the
        set-up checks a fresh run makes (episode subset, NaN/inf). Otherwise (resuming) keep the
        loaded ones, which must come from this dataset. `run`: the training run's parsed config
        (default: :func:`lerobot_pam.run_context.training_config`).
        """
        root = sketch_root_for(config, meta)
        if refit:
            require_known_training_episodes(meta, run)
            if config is not None:
                check_training_data_finite(config, meta)
        self.dataset_root, self._table = root, None
        self.training_episodes = _episode_list(getattr(meta, "training_episodes", None))
        if not refit and self.fitted_on is not None:
            fingerprint = dataset_fingerprint(root, meta, table=self.configuration_table())
            if fingerprint is not None and fingerprints_differ(fingerprint, self.fitted_on):
                raise ValueError(
                    f"Resuming PAM on a dataset ({fingerprint}) other than the one its sketch statistics were "
                    f"fitted on ({self.fitted_on}). Resume with that dataset's --dataset.root, or fine-tune on "
                    "this one (--policy.path=<checkpoint> without --resume), which refits them."
                )
        if refit:
            self.fit_statistics()
            self.require_same_statistics_on_every_rank()
            logging.info(
                f"PAM sketch step: statistics and tolerance refitted on {root} "
                f"({'all' if self.training_episodes is None else len(self.training_episodes)} training episodes)."
            )
        self._bound = True

    def _bind_to_training_run(self) -> None:
        """A step loaded from a checkpoint meets its first training batch: bind it to the run's dataset.

        The run is the one lerobot-pam-train handed over or LeRobot's train(cfg) on the stack
        (:func:`lerobot_pam.run_context.training_config`); outside any, a step with no dataset raises,
        naming how this process was started.
        """
        cfg = training_config()
        if cfg is not None:
            meta = RUNTIME_DATASET_META.of(cfg.policy, None)
            if meta is None:
                raise RUNTIME_DATASET_META.error("make_policy left the run's cfg.policy without it")
            return self.bind_dataset(meta, cfg.policy, refit=not cfg.resume, run=cfg)
        if self.dataset_root is None:
            raise ValueError(
                f"The PAM sketch step got a training batch (with `index`) in `{entry_point()}`, which is no "
                "LeRobot training run (lerobot-train, lerobot-pam-train, python -m lerobot.scripts.lerobot_train, "
                "each also under accelerate launch), and knows no dataset to read configurations from: a step "
                "loaded from a checkpoint is bound to the dataset of the training run that uses it. Train "
                "through one of those, or call step.bind_dataset(dataset.meta, refit=True) or set "
                "--policy.sketch_dataset_root=<LeRobotDataset root>."
            )
        self._bound = True  # built by hand with an explicit dataset_root

    def require_same_statistics_on_every_rank(self) -> None:
        """Under accelerate each rank fits the statistics itself: check they are bitwise the same."""
        normalizer = self.normalizer
        value = digest(normalizer.minimum, normalizer.maximum, self._eps)
        require_same_on_every_rank("PAM sketch statistics (each rank fits them)", value)

    @property
    def normalizer(self) -> SketchNormalizer:
        """The fitted (fit_statistics) or loaded (load_state_dict) statistics."""
        if self._normalizer is None:
            raise RuntimeError(
                "The PAM sketch step has no normalization statistics yet: call fit_statistics() "
                "(make_pam_pre_post_processors does) or load a saved pipeline."
            )
        return self._normalizer

    def sketch_dims(self, state_dim: int) -> list[int]:
        if self._sketch_dims is None:
            excluded = resolve_excluded_dims(self.state_names, self.exclude_dims, state_dim)
            self._sketch_dims = [i for i in range(state_dim) if i not in excluded]
        return self._sketch_dims

    def fit_anchors(self, frame_index: np.ndarray | torch.Tensor) -> torch.Tensor:
        """Un-normalized predicted coefficients z_1..z_{M-1} (B, M-1, d_q) float32.

        Paper: Sec. 3.2 (the M - 1 predicted coefficients; z_0 = 0 dropped).
        """
        frame_index = np.asarray(torch.as_tensor(frame_index).reshape(-1).cpu())
        table = self.configuration_table()
        eps = self._eps if self._eps is not None else table.eps
        chunks = []
        for start in range(0, len(frame_index), STATS_BATCH):
            paths, lengths = table.remaining_paths(frame_index[start : start + STATS_BATCH])
            chunks.append(self._fitter(paths, lengths, eps=eps)[:, 1:].float())
        return torch.cat(chunks)

    # ------------------------------------------------------------------ pipeline step

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        transition = transition.copy()
        observation = transition.get(TransitionKey.OBSERVATION) or {}
        complementary = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        state = observation.get(self.state_key)
        if state is not None:
            current = state[:, -1] if state.ndim == 3 else state  # (B, d_s) the current step
            complementary[CONFIGURATION] = current[..., self.sketch_dims(current.shape[-1])].float()
        if complementary.get("index") is not None:
            if not self._bound:
                self._bind_to_training_run()
            targets = self.fit_anchors(complementary["index"])
            complementary[SKETCH_TARGET] = self.normalizer.normalize(targets)
        elif self._normalizer is None:
            raise ValueError(f"PAM's sketch step has no statistics (neither fitted nor loaded). {BLIND_FIX}")
        if self._normalizer is not None:
            complementary[SKETCH_MIN] = self._normalizer.minimum
            complementary[SKETCH_MAX] = self._normalizer.maximum
        transition[TransitionKey.COMPLEMENTARY_DATA] = complementary
        return transition

    def get_config(self) -> dict[str, Any]:
        return {
            "num_control_points": self.num_control_points,
            "num_phase_samples": self.num_phase_samples,
            "parameterization": self.parameterization,
            "state_key": self.state_key,
            "exclude_dims": self.exclude_dims,
            "state_names": self.state_names,
            "drop_n_last_frames": self.drop_n_last_frames,
            "training_episodes": self.training_episodes,
            "fitted_on": self.fitted_on,
        }

    def state_dict(self) -> dict[str, torch.Tensor]:
        if self._normalizer is None and self.dataset_root is not None:
            self.fit_statistics()
        if self._normalizer is None:
            return {}
        state = {
            "sketch_min": self._normalizer.minimum.clone(),
            "sketch_max": self._normalizer.maximum.clone(),
        }
        if self._eps is not None:
            state["eps"] = torch.tensor(self._eps, dtype=torch.float64)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if "sketch_min" in state:
            self._normalizer = SketchNormalizer(state["sketch_min"].float(), state["sketch_max"].float())
        if "eps" in state:
            self._eps = float(state["eps"])

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _episode_list(episodes) -> list[int] | None:
    return None if episodes is None else sorted(int(episode) for episode in episodes)


def sketch_root_for(config: PamConfig | None, meta: Any) -> str:
    """Where a training run on `meta`'s dataset reads configurations: --policy.sketch_dataset_root if
    given, else the dataset itself. Targets are looked up by the training frames' `index`, so a given
    root must hold the same dataset (a copy: same episodes, frames and fps), or every target would
    belong to another frame."""
    root = (config.sketch_dataset_root if config is not None else None) or str(meta.root)
    if root != str(meta.root):
        given, trained = dataset_fingerprint(root), dataset_fingerprint(meta.root, meta)
        if given is None or fingerprints_differ(given, trained):
            raise ValueError(
                f"--policy.sketch_dataset_root={root} ({given or 'no meta/info.json'}) is not the dataset this "
                f"run trains on ({meta.root}: {trained}). PAM reads each training frame's configuration path "
                "by its `index`, so it must be that dataset or a copy of it: drop the flag (PAM reads the "
                "training dataset) or point it at a copy."
            )
    return root


def make_sketch_step(config: PamConfig, dataset_meta: Any | None = None) -> PamSketchTargetStep:
    """The sketch step for `config`, reading the dataset LeRobot trains on unless told otherwise.

    Its statistics are fitted here over the training episodes: `meta.training_episodes` (set by
    lerobot-pam-train from --dataset.episodes; set it on the meta you pass when calling this
    factory yourself), None or absent meaning every episode under the dataset root.
    """
    meta = dataset_meta if dataset_meta is not None else RUNTIME_DATASET_META.of(config, None)
    root = config.sketch_dataset_root or (str(meta.root) if meta is not None else None)
    if config.sketch_state_names is None and meta is not None:
        config.set_dataset_feature_metadata(meta.features)
    if root is not None and not (Path(root) / "data").is_dir():
        raise FileNotFoundError(
            f"--policy.sketch_dataset_root={root} holds no LeRobotDataset (no data/ folder); "
            "point it at the dataset root that has meta/ and data/."
        )
    if meta is not None and hasattr(meta, "root"):
        root = sketch_root_for(config, meta)
    step = PamSketchTargetStep(
        num_control_points=config.num_control_points,
        num_phase_samples=config.num_phase_samples,
        parameterization=config.sketch_parameterization,
        state_key=config.sketch_state_key,
        exclude_dims=config.sketch_exclude_dims,
        state_names=config.sketch_state_names,
        dataset_root=root,
        drop_n_last_frames=config.drop_n_last_frames,
        training_episodes=_episode_list(getattr(meta, "training_episodes", None)),
    )
    if root is not None:
        step.fit_statistics()
        step.require_same_statistics_on_every_rank()
    return step


def require_normalization_stats(*steps: NormalizerProcessorStep | UnnormalizerProcessorStep) -> None:
    """Raise if a (un)normalizer step has no statistics for a feature it normalizes: a blind policy."""
    missing = sorted(
        {
            key
            for step in steps
            for key, feature in step.features.items()
            if step.norm_map.get(feature.type, NormalizationMode.IDENTITY) is not NormalizationMode.IDENTITY
            and key not in step.stats
        }
    )
    if missing:
        raise ValueError(f"PAM's processors have no normalization statistics for {missing}. {BLIND_FIX}")


def make_pam_pre_post_processors(
    config: PamConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta: Any | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """LeRobot's default policy steps with PAM's observation check after the batch dimension (another
    robot's observation is an error naming the features) and the sketch step before the device move."""
    meta = dataset_meta if dataset_meta is not None else RUNTIME_DATASET_META.of(config, None)
    if meta is not None:
        run = training_config()  # None outside a LeRobot training run (a script building processors)
        refuse_streaming(run)  # once, with the reason and the fix
        # plain lerobot-train on a subset: an error, not leaked stats
        require_known_training_episodes(meta, run)
        check_training_data_finite(config, meta)  # NaN/inf in the trained columns: an error at set-up
    steps = make_default_policy_processor_steps(config, dataset_stats)
    require_normalization_stats(steps.normalize, steps.unnormalize)
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        ObservationShapeCheckStep.for_config(config),
    ]
    if config.use_sketch:
        input_steps.append(make_sketch_step(config, dataset_meta))
    input_steps += [steps.to_device, steps.normalize]
    return make_policy_processor_pipelines(
        input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu]
    )
