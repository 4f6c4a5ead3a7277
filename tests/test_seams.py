"""Every LeRobot internal PAM reads or patches lives in one place, `lerobot_pam.seams`, and each declared
seam still resolves in the installed LeRobot and names a test that exists. Run this first when
upgrading LeRobot, then the tests the seams name."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import logging
import os
import pkgutil
import re
from pathlib import Path

import pytest

from lerobot_pam import seams
from lerobot_pam.seams import AttributeSeam, LeRobotSeamError, LocalSeam

REPO = Path(__file__).resolve().parents[1]
LOCAL_SEAMS = [value for value in vars(seams).values() if isinstance(value, LocalSeam)]
ATTRIBUTE_SEAMS = [value for value in vars(seams).values() if isinstance(value, AttributeSeam)]
SOURCES = sorted((REPO / "src").rglob("*.py"))


def seam_id(seam: LocalSeam | AttributeSeam) -> str:
    return f"{seam.qualname}:{seam.local}" if isinstance(seam, LocalSeam) else seam.qualname


@pytest.fixture(autouse=True)
def _no_logs_here(tmp_path, monkeypatch):
    """Importing LeRobot's policy server opens a log file under ./logs: keep it out of the repository."""
    monkeypatch.chdir(tmp_path)


@pytest.mark.parametrize("seam", LOCAL_SEAMS, ids=seam_id)
def test_every_frame_seam_is_a_local_of_its_lerobot_function(seam):
    import importlib

    function = inspect.unwrap(getattr(importlib.import_module(seam.module), seam.function))
    assert os.path.realpath(function.__code__.co_filename) == seams.lerobot_file(seam.path)
    assert seam.local in function.__code__.co_varnames, f"{seam.qualname}() has no `{seam.local}`"


@pytest.mark.parametrize("seam", ATTRIBUTE_SEAMS, ids=seam_id)
def test_every_attribute_seam_resolves_in_the_installed_lerobot(seam):
    if seam.set_by is None:
        seam.resolve()
        return
    seam.owner()  # the class whose objects get the attribute
    setter = inspect.unwrap(pkgutil.resolve_name(seam.set_by))
    assert seam.attribute in setter.__code__.co_names, f"{seam.set_by} no longer sets `{seam.attribute}`"


def test_every_seam_names_a_test_that_exists():
    tests = {
        f"tests/{path.name}::{node.name}"
        for path in (REPO / "tests").glob("test_*.py")
        for node in ast.parse(path.read_text()).body
        if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")
    }
    missing = {seam_id(seam): seam.test for seam in LOCAL_SEAMS + ATTRIBUTE_SEAMS if seam.test not in tests}
    assert not missing
    assert all(seam.lacks and seam.purpose for seam in LOCAL_SEAMS + ATTRIBUTE_SEAMS)


def test_a_missing_lerobot_name_is_an_error_naming_the_seam_the_version_and_the_install():
    renamed = dataclasses.replace(seams.TRAIN_MAKE_DATASETS, name="make_datasets_of_a_later_lerobot")
    message = (
        r"LeRobot's lerobot\.scripts\.lerobot_train\.make_datasets_of_a_later_lerobot: lerobot-pam-train "
        r".*LeRobot 0\.6\.1 .*has no `make_datasets_of_a_later_lerobot`.*pip install 'lerobot==0\.6\.1'"
    )
    with pytest.raises(LeRobotSeamError, match=message):
        renamed.resolve()
    with pytest.raises(LeRobotSeamError, match=message):
        renamed.patched(None)
    with pytest.raises(LeRobotSeamError, match=r"its object has no `_tolerance_s`"):
        seams.READER_TOLERANCE.of(object())


def test_a_patched_name_is_restored_on_exit():
    from lerobot.datasets import factory

    original = factory.LeRobotDataset
    with seams.FACTORY_DATASET_CLASS.patched(int):
        assert factory.LeRobotDataset is int
    assert factory.LeRobotDataset is original


def test_only_seams_reads_call_stacks_or_patches_modules():
    """A frame read or a patched module name anywhere else would be a seam outside the one home."""
    offenders = [
        f"{path.relative_to(REPO)}: {pattern}"
        for path in SOURCES
        if path.name != "seams.py"
        for pattern in ("_getframe", "f_locals", "patch.object", "unittest.mock")
        if pattern in path.read_text()
    ]
    assert not offenders


def test_every_reader_internal_the_fast_dataset_reads_is_a_declared_seam():
    declared = {seam.attribute for seam in seams.READER_SEAMS}
    source = (REPO / "src/lerobot_pam/fast_dataset.py").read_text()
    assert set(re.findall(r"\breader\.(_?\w+)\b", source)) <= declared


def test_every_lerobot_server_member_pam_overrides_is_a_declared_seam():
    from lerobot_pam.policy_server import LeRobotPolicyServer, PamPolicyServer

    overridden = {
        name
        for name in vars(PamPolicyServer)
        if hasattr(LeRobotPolicyServer, name) and not name.startswith("__")
    }
    declared = {seam.attribute for seam in seams.SERVER_SEAMS if seam.name.startswith("PolicyServer.")}
    assert overridden == declared


def test_a_config_error_is_logged_before_draccus_rewords_it(caplog):
    import draccus
    from draccus.utils import ParsingError

    from lerobot_pam.configuration_pam import PamConfig

    with caplog.at_level(logging.ERROR), pytest.raises(ParsingError, match="Couldn't instantiate class"):
        draccus.decode(PamConfig, {"horizon": 0})
    assert "PamConfig: horizon must be >= 1, got 0." in caplog.text
