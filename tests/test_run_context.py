"""The training run's context reaches PAM's checks on every entry point: handed over by
lerobot-pam-train, found in LeRobot's own frames by source file elsewhere (`python -m`, whose module is
`__main__`, included), and an error naming the seam, never a skipped check, where it cannot be found."""

from __future__ import annotations

import logging
import sys
from types import SimpleNamespace

import pytest
import torch
from clis import RENAMED_TRAIN_CFG, broken_train_seam, run, train_command

from lerobot_pam import ranks, seams
from lerobot_pam.datasets import EMBEDDED_REPO_IDS, KEYPOINTS, embedded_dataset_root
from lerobot_pam.processor_pam import PamSketchTargetStep
from lerobot_pam.run_context import hand_over, release, training_config
from lerobot_pam.seams import LeRobotSeamError, lerobot_file

ROOT = embedded_dataset_root(KEYPOINTS)
REPO = EMBEDDED_REPO_IDS[KEYPOINTS]


def as_lerobots(path: str, source: str, module_name: str = "__main__") -> dict:
    """Run `source` as code of LeRobot's file `path` (its co_filename), in a module called `module_name`."""
    namespace = {"__name__": module_name, "training_config": training_config}
    exec(compile(source, lerobot_file(path), "exec"), namespace)
    return namespace


def parsed_run(**dataset) -> SimpleNamespace:
    fields = {"episodes": None, "eval_split": 0.0, "streaming": False, **dataset}
    return SimpleNamespace(dataset=SimpleNamespace(**fields), policy=SimpleNamespace(), resume=False)


@pytest.mark.parametrize("module_name", ["lerobot.scripts.lerobot_train", "__main__"])
def test_lerobots_train_frame_is_found_by_its_file_whatever_the_module_is_called(module_name):
    """`lerobot-train` imports the module by name; `python -m` and `accelerate launch -m` run it as __main__."""
    cfg = parsed_run()
    train = as_lerobots(
        "scripts/lerobot_train.py", "def train(cfg):\n    return training_config()\n", module_name
    )
    assert train["train"](cfg) is cfg
    # the name alone is not LeRobot's: the same function from another file is no training run
    impostor = {"__name__": "lerobot.scripts.lerobot_train", "training_config": training_config}
    exec("def train(cfg):\n    return training_config()\n", impostor)
    assert impostor["train"](cfg) is None
    assert training_config() is None  # no training run here


@pytest.mark.parametrize(
    ("source", "found"),
    [
        (
            "def train(config):\n    return training_config()\n",
            r"train\(\) is running but has no local `cfg`",
        ),
        ("def run_training(cfg):\n    return training_config()\n", r"is running but no train\(cfg\) call"),
        ("def train(cfg):\n    return training_config()\n", r"its `cfg` is a int, not a TrainPipelineConfig"),
    ],
    ids=["renamed-local", "renamed-function", "other-type"],
)
def test_a_renamed_lerobot_seam_is_an_error_naming_it_and_the_version(source, found):
    namespace = as_lerobots("scripts/lerobot_train.py", source)
    [function] = [value for name, value in namespace.items() if name in ("train", "run_training")]
    with pytest.raises(
        LeRobotSeamError,
        match=rf"`cfg` of LeRobot's lerobot\.scripts\.lerobot_train\.train\(\).*LeRobot 0\.6\.1 .*{found}.*"
        r"never skips one.*pip install 'lerobot==0\.6\.1'",
    ):
        function(7)


def test_lerobot_pam_train_hands_its_config_over_and_lets_go():
    cfg = parsed_run(episodes=[0, 1])
    hand_over(cfg)
    try:
        assert training_config() is cfg  # no LeRobot frame needed
    finally:
        release()
    assert training_config() is None


def test_an_unsupported_lerobot_is_refused_where_a_seam_is_read_and_warned_about_at_import(
    monkeypatch, caplog
):
    import importlib.metadata

    import lerobot

    train = as_lerobots("scripts/lerobot_train.py", "def train(cfg):\n    return training_config()\n")[
        "train"
    ]
    monkeypatch.setattr(lerobot, "__version__", "0.6.2")
    with pytest.raises(RuntimeError, match=r"found lerobot 0\.6\.2.*pip install 'lerobot==0\.6\.1'"):
        train(parsed_run())
    monkeypatch.setattr(importlib.metadata, "version", lambda name: "0.6.2")
    with caplog.at_level(logging.WARNING, logger="lerobot_pam"):
        seams.warn_if_unsupported_lerobot()
    assert "found lerobot 0.6.2" in caplog.text


def test_a_loaded_step_meeting_a_training_batch_outside_a_training_run_names_the_entry_point():
    step = PamSketchTargetStep()  # what a checkpoint's pipeline restores: no dataset
    step.load_state_dict({"sketch_min": -torch.ones(11, 2), "sketch_max": torch.ones(11, 2)})
    batch = {"observation": {}, "complementary_data": {"index": torch.tensor([0])}}
    with pytest.raises(
        ValueError, match=r"training batch \(with `index`\) in `.+`, which is no LeRobot training run"
    ):
        step(batch)


def test_ranks_that_disagree_are_an_error_naming_them(monkeypatch, caplog):
    distributed = torch.distributed
    monkeypatch.setattr(distributed, "is_initialized", lambda: True)
    monkeypatch.setattr(distributed, "get_world_size", lambda: 2)
    monkeypatch.setattr(distributed, "get_rank", lambda: 0)
    gathered = ["a1", "b2"]
    monkeypatch.setattr(
        distributed, "all_gather_object", lambda out, value: out.__setitem__(slice(None), gathered)
    )
    with pytest.raises(
        RuntimeError,
        match=r"sketch statistics differ across the 2 training processes: rank 0 has 'a1', rank 1 has 'b2'",
    ):
        ranks.require_same_on_every_rank("sketch statistics", "a1")
    gathered[1] = "a1"
    with caplog.at_level(logging.INFO, logger="lerobot_pam"):
        assert ranks.require_same_on_every_rank("sketch statistics", "a1") == 2
    assert "sketch statistics: identical on all 2 ranks (a1)" in caplog.text


# ---------------------------------------------------------------------- the entry points, as subprocesses
# (lerobot-pam-train under the same broken seam, and python -m under accelerate: tests/test_accelerate.py)


@pytest.fixture(scope="module")
def broken_seam(tmp_path_factory) -> dict:
    return broken_train_seam(tmp_path_factory.mktemp("broken_seam"))


@pytest.mark.slow
@pytest.mark.parametrize("launch", ["lerobot-train", "python -m lerobot.scripts.lerobot_train"])
def test_where_lerobots_frame_lacks_the_config_plain_training_stops_at_set_up(tmp_path, broken_seam, launch):
    """`python -m` runs the module as __main__ (what `accelerate launch -m` does in each process)."""
    command = train_command(REPO, ROOT, tmp_path / "run", 1)
    if launch != "lerobot-train":
        command = [sys.executable, "-m", "lerobot.scripts.lerobot_train", *command[1:]]
    result = run(command, check=False, env=broken_seam)
    assert result.returncode != 0
    assert f"has no local `{RENAMED_TRAIN_CFG}`" in result.stderr and "never skips one" in result.stderr, (
        result.stderr[-3000:]
    )
