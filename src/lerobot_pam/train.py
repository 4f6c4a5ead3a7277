"""``lerobot-pam-train``: ``lerobot-train`` reading its data through :class:`FastLeRobotDataset`.

Same flags, same ``main()``, same training loop: this runs ``lerobot.scripts.lerobot_train.main``
with two names bound differently for the duration of the call:

* ``lerobot_train.make_train_eval_datasets`` -> :func:`make_train_eval_datasets` below, which
* calls LeRobot's own ``lerobot.datasets.factory.make_train_eval_datasets`` with the factory's
  ``LeRobotDataset`` bound to :class:`FastLeRobotDataset`, then gives the training dataset
  normalization stats over its own episodes (:func:`use_training_episode_stats`).

Why this is the cleanest mechanism LeRobot 0.6.1 allows: its dataset config
(``DatasetConfig``) is a plain dataclass, not a plugin registry like ``--policy.type``, and
``train()`` builds its datasets inside itself with no parameter to pass one in, so the only seam
is the module-level name ``train()`` looks up at call time. Swapping that name (rather than copying
``train()``, ~400 lines) keeps every flag, ``--resume``/``--config_path``, checkpointing, the
``EpisodeAwareSampler`` and ``accelerate launch`` (each process runs this ``main()``) exactly
LeRobot's; and constructing the dataset through LeRobot's factory (rather than re-implementing it)
keeps its delta-timestamp resolution, eval split, ImageNet stats and constructor arguments
(``return_uint8``, ``tolerance_s``, video backend, ...) exactly LeRobot's too. Both bindings are
scoped with ``unittest.mock.patch.object`` and restored on exit. A streaming dataset
(``--dataset.streaming=true``) is refused before anything is read, with the reason
(:data:`lerobot_pam.training_checks.STREAMING_REFUSAL`); plain ``lerobot-train`` refuses it the same way.
The LeRobot version is checked first: the reader uses internals of the supported versions.

Run it like ``lerobot-train``: ``lerobot-pam-train --policy.type=pam --dataset.repo_id=... ...``,
or under accelerate: ``accelerate launch -m lerobot_pam.train ...``.
"""

from __future__ import annotations

import logging
from unittest.mock import patch

from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import factory
from lerobot.scripts import lerobot_train

from lerobot_pam.compatibility import require_supported_lerobot
from lerobot_pam.fast_dataset import FastLeRobotDataset
from lerobot_pam.training_checks import refuse_streaming
from lerobot_pam.training_stats import use_training_episode_stats


def make_train_eval_datasets(cfg: TrainPipelineConfig):
    """LeRobot's ``make_train_eval_datasets`` building :class:`FastLeRobotDataset` s, with training stats."""
    refuse_streaming(cfg)
    with patch.object(factory, "LeRobotDataset", FastLeRobotDataset):
        train_dataset, eval_dataset = factory.make_train_eval_datasets(cfg)
    train_dataset.load_tensors()  # once here, not per DataLoader worker (the eval split's datasets stay lazy)
    use_training_episode_stats(train_dataset)
    logging.info(f"lerobot-pam-train: reading {train_dataset.num_frames} frames with FastLeRobotDataset.")
    return train_dataset, eval_dataset


def main() -> None:
    require_supported_lerobot()
    with patch.object(lerobot_train, "make_train_eval_datasets", make_train_eval_datasets):
        lerobot_train.main()


if __name__ == "__main__":
    main()
