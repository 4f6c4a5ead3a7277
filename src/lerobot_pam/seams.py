"""Every place lerobot-pam reads or patches LeRobot internals, and the LeRobot it was written against.

LeRobot 0.6.1 hands a policy plugin its own config and the dataset's metadata, and has no hook for
much else PAM needs: the training run's config, the env or loop's control rate, a dataset class for
``lerobot-train``, a third-party policy in the async-inference server. Where PAM reaches past that,
the place is declared here, each with what 0.6.1 lacks (``lacks``), what PAM reads or patches and
why (``purpose``) and the test that breaks when LeRobot changes it (``test``). Upgrading LeRobot:
run ``tests/test_seams.py`` (every seam still resolves in the installed LeRobot, every named test
exists), then the tests the seams name. Two kinds:

- :class:`LocalSeam`: a local of a LeRobot function, read from its frame on the call stack
  (:func:`caller_local`): a read of LeRobot's arguments, no patching. A frame is LeRobot's by its
  source file (the resolved path of the file inside the installed ``lerobot`` package) and function
  name, never by the module's ``__name__``, which is ``__main__`` under
  ``python -m lerobot.scripts.lerobot_train`` and ``accelerate launch -m``.
- :class:`AttributeSeam`: a name in a LeRobot module (a function, class, method, module global, or
  an attribute LeRobot's objects get) that PAM calls, subclasses, binds for a call or reads. The code
  reaches it through the seam (:meth:`~AttributeSeam.resolve`, :meth:`~AttributeSeam.of`,
  :meth:`~AttributeSeam.patched`), so a renamed internal fails at one place, named.

A seam that cannot find what it reads raises :class:`LeRobotSeamError`, naming the seam, the running
LeRobot version and the install command. The version gate (:data:`SUPPORTED_LEROBOT`) refuses
another LeRobot where a frame seam is read and at ``lerobot-pam-train`` and policy-server start-up.
One more frame read is kept here, draccus's (LeRobot's CLI parser): :func:`draccus_decoding`.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import logging
import os
import sys
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from types import FrameType
from typing import Any
from unittest.mock import patch

SUPPORTED_LEROBOT = ("0.6.1",)  # versions whose private API (reader, CLI frames) lerobot-pam is tested on
INSTALL_SUPPORTED = f"pip install 'lerobot=={SUPPORTED_LEROBOT[-1]}'"
_MISSING = object()


class LeRobotSeamError(RuntimeError):
    """A LeRobot internal that PAM reads is not where LeRobot 0.6.1 has it."""


def lerobot_version() -> str:
    import lerobot

    return getattr(lerobot, "__version__", "unknown")


def unsupported_lerobot_message(version: str) -> str | None:
    """Why `version` of LeRobot is not supported, with the version to install; None if it is."""
    if version in SUPPORTED_LEROBOT:
        return None
    return (
        f"lerobot-pam needs LeRobot {' or '.join(SUPPORTED_LEROBOT)} (it uses that version's dataset reader "
        f"and CLI internals); found lerobot {version}. Install a supported one: {INSTALL_SUPPORTED}."
    )


def require_supported_lerobot(version: str | None = None) -> None:
    """Raise if the installed LeRobot is not one lerobot-pam's use of its internals was tested on."""
    message = unsupported_lerobot_message(lerobot_version() if version is None else version)
    if message is not None:
        raise RuntimeError(message)


def warn_if_unsupported_lerobot() -> None:
    """At import: warn (the seams refuse when read) if the installed LeRobot is not a supported one."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        message = unsupported_lerobot_message(version("lerobot"))
    except PackageNotFoundError:
        message = unsupported_lerobot_message("not installed")
    if message is not None:
        logging.getLogger("lerobot_pam").warning(message)


# ---------------------------------------------------------------------- locals of LeRobot's frames


@dataclass(frozen=True)
class LocalSeam:
    """A local of a LeRobot function that PAM reads from its frame: where it lives and what it is for."""

    path: str  # the source file, relative to the installed lerobot package
    function: str
    local: str
    purpose: str  # what PAM checks with it, for the error message
    lacks: str = ""  # what LeRobot 0.6.1 does not hand a plugin
    test: str = ""  # tests/<file>.py::<test> that breaks when LeRobot changes it

    @property
    def module(self) -> str:
        return f"lerobot.{self.path.removesuffix('.py').replace('/', '.')}"

    @property
    def qualname(self) -> str:
        return f"{self.module}.{self.function}"


TRAIN_SEAM = LocalSeam(
    "scripts/lerobot_train.py",
    "train",
    "cfg",
    "the training run's episodes, streaming and resume (subset refusal, fine-tune refit)",
    lacks="plain lerobot-train hands a plugin the policy config and dataset.meta, not the run's config",
    test="tests/test_finetune.py::test_plain_lerobot_train_reads_the_subset_from_a_config_file",
)
MAKE_POLICY_SEAM = LocalSeam(
    "policies/factory.py",
    "make_policy",
    "env_cfg",
    "the env's control rate and features",
    lacks="a policy loaded by lerobot-eval is not told the env it will run in",
    test="tests/test_compatibility.py::test_a_checkpoint_run_at_another_rate_is_an_error_naming_both_rates_and_the_flag",
)
MAKE_POLICY_RENAME_SEAM = LocalSeam(
    "policies/factory.py",
    "make_policy",
    "rename_map",
    "the env's feature names after --rename_map",
    lacks="a policy loaded by lerobot-eval is not told the rename map applied to the env's features",
    test="tests/test_compatibility.py::test_a_checkpoint_of_another_robot_names_the_features_instead_of_a_state_dict_error",
)
ROLLOUT_SEAM = LocalSeam(
    "rollout/context.py",
    "build_rollout_context",
    "cfg",
    "lerobot-rollout's --fps",
    lacks="a policy loaded by lerobot-rollout is not told the loop's --fps",
    test="tests/test_rollout.py::test_lerobot_rollout_at_another_rate_than_the_training_data_is_refused",
)


@functools.cache
def lerobot_file(path: str) -> str:
    """The resolved path of `path` (relative) inside the installed lerobot package."""
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise LeRobotSeamError(
            f"lerobot-pam reads LeRobot internals, but LeRobot is not installed: {INSTALL_SUPPORTED}."
        )
    return os.path.realpath(Path(next(iter(spec.submodule_search_locations))) / path)


@functools.cache
def _resolved(filename: str) -> str:
    return os.path.realpath(filename)


def is_lerobot_frame(frame: FrameType, path: str) -> bool:
    """Whether `frame` runs code of LeRobot's file `path` (by resolved source file, whatever its __name__)."""
    return _resolved(frame.f_code.co_filename) == lerobot_file(path)


def seam_error(seam: LocalSeam, found: str) -> LeRobotSeamError:
    return LeRobotSeamError(
        f"lerobot-pam reads `{seam.local}` of LeRobot's {seam.qualname}() for {seam.purpose}; in the running "
        f"LeRobot {lerobot_version()} {found}, so PAM cannot make that check (it never skips one). lerobot-pam "
        f"was written against LeRobot {' or '.join(SUPPORTED_LEROBOT)}: {INSTALL_SUPPORTED}."
    )


def caller_local(seam: LocalSeam) -> Any | None:
    """The seam's local of the innermost active call of LeRobot's `seam.function`.

    None when no such call is on the stack. Raises :class:`LeRobotSeamError` when the call is there but
    the local is not (LeRobot renamed it), or when LeRobot is another version than the supported ones.
    """
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == seam.function and is_lerobot_frame(frame, seam.path):
            require_supported_lerobot()
            if seam.local not in frame.f_locals:
                raise seam_error(seam, f"{seam.function}() is running but has no local `{seam.local}`")
            return frame.f_locals[seam.local]
        frame = frame.f_back
    return None


def lerobot_file_on_stack(path: str) -> bool:
    """Whether any active frame runs code of LeRobot's file `path`."""
    frame = sys._getframe(1)
    while frame is not None:
        if is_lerobot_frame(frame, path):
            return True
        frame = frame.f_back
    return False


DRACCUS_DECODING = "draccus.parsers.decoding"  # the module whose frames decode a config (draccus 0.11)


def draccus_decoding() -> bool:
    """True while draccus decodes a config (CLI flags or config.json).

    draccus (LeRobot's CLI parser) replaces a config's ValueError by "Couldn't instantiate class
    PamConfig", so PamConfig logs its message first while this holds; tested by
    tests/test_seams.py::test_a_config_error_is_logged_before_draccus_rewords_it.
    """
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_globals.get("__name__") == DRACCUS_DECODING:
            return True
        frame = frame.f_back
    return False


# ---------------------------------------------------------------------- names in LeRobot's modules


@dataclass(frozen=True)
class AttributeSeam:
    """A name in a LeRobot module that PAM calls, subclasses, binds for a call or reads."""

    module: str  # e.g. "lerobot.scripts.lerobot_train"
    name: str  # dotted inside the module: "make_train_eval_datasets", "DatasetReader._query_videos"
    purpose: str  # what PAM does with it
    lacks: str  # what LeRobot 0.6.1 lacks that makes PAM reach for it
    test: str  # tests/<file>.py::<test> that breaks when LeRobot changes it
    set_by: str | None = None  # an attribute of LeRobot's objects: the function that sets it (dotted path)

    @property
    def qualname(self) -> str:
        return f"{self.module}.{self.name}"

    @property
    def attribute(self) -> str:
        return self.name.rsplit(".", 1)[-1]

    def error(self, found: str) -> LeRobotSeamError:
        return LeRobotSeamError(
            f"lerobot-pam uses LeRobot's {self.qualname}: {self.purpose}. In the running LeRobot "
            f"{lerobot_version()} {found}. lerobot-pam was written against LeRobot "
            f"{' or '.join(SUPPORTED_LEROBOT)}: {INSTALL_SUPPORTED}."
        )

    def _walk(self, parts: list[str]) -> Any:
        try:
            value = importlib.import_module(self.module)
        except ModuleNotFoundError:
            raise self.error(f"there is no module {self.module}") from None
        for part in parts:
            found = getattr(value, part, _MISSING)
            if found is _MISSING and is_dataclass(value):  # a field without a class-level default
                found = {field.name: field for field in fields(value)}.get(part, _MISSING)
            if found is _MISSING:
                raise self.error(f"{getattr(value, '__name__', value)} has no `{part}`")
            value = found
        return value

    def resolve(self) -> Any:
        """The name's value (a dataclass field: its ``Field``); raises, naming the seam, where it is missing."""
        return self._walk(self.name.split("."))

    def of(self, obj: Any, default: Any = _MISSING) -> Any:
        """The attribute on LeRobot's object `obj` (``set_by`` seams); where it is missing, `default` or raise."""
        value = getattr(obj, self.attribute, default)
        if value is _MISSING:
            raise self.error(f"its {type(obj).__name__} has no `{self.attribute}`")
        return value

    def owner(self) -> Any:
        """The module or class the name is an attribute of; raises naming the seam where it is missing."""
        return self._walk(self.name.split(".")[:-1])

    def patched(self, value: Any):
        """A context manager binding the name to `value` for its duration (restored on exit)."""
        self.resolve()
        return patch.object(self.owner(), self.attribute, value)


# lerobot-train: DatasetConfig is a plain dataclass (no registry like --policy.type) and train() builds its
# datasets itself, with no parameter to pass one in: lerobot-pam-train swaps the names train() looks up.
TRAIN_MAKE_DATASETS = AttributeSeam(
    "lerobot.scripts.lerobot_train",
    "make_train_eval_datasets",
    "lerobot-pam-train binds it to its own for the run, which builds FastLeRobotDataset and hands the "
    "run's config to PAM's checks",
    "a way to give lerobot-train a dataset class; train() looks this name up at call time",
    "tests/test_fast_dataset.py::test_lerobot_pam_train_trains_and_resumes_on_an_episode_subset",
)
FACTORY_MAKE_DATASETS = AttributeSeam(
    "lerobot.datasets.factory",
    "make_train_eval_datasets",
    "PAM's make_train_eval_datasets calls it, keeping LeRobot's delta timestamps, eval split and arguments",
    "a dataset factory that takes a dataset class",
    "tests/test_fast_dataset.py::test_factory_builds_fast_datasets_with_training_stats",
)
FACTORY_DATASET_CLASS = AttributeSeam(
    "lerobot.datasets.factory",
    "LeRobotDataset",
    "bound to FastLeRobotDataset for the factory call",
    "a dataset factory that takes a dataset class",
    "tests/test_fast_dataset.py::test_factory_builds_fast_datasets_with_training_stats",
)
# lerobot-pam-train --budget_minutes: a short run of the same command, timed by LeRobot's own loop.
TRAIN_UPDATE_POLICY = AttributeSeam(
    "lerobot.scripts.lerobot_train",
    "update_policy",
    "--budget_minutes's calibration times the interval between two calls: one training step",
    "a per-step timing hook in train()'s loop; the loop looks this name up at every step",
    "tests/test_budget.py::test_a_budget_calibrates_then_trains_the_steps_that_fit",
)
TRAIN_SAVE_CHECKPOINT = AttributeSeam(
    "lerobot.scripts.lerobot_train",
    "save_checkpoint",
    "--budget_minutes's calibration times its one checkpoint save",
    "a checkpoint hook in train(); the loop looks this name up at every save",
    "tests/test_budget.py::test_a_budget_calibrates_then_trains_the_steps_that_fit",
)
TRAIN_SHOULD_SAVE = AttributeSeam(
    "lerobot.scripts.lerobot_train",
    "should_save_checkpoint",
    "--budget_minutes's resumed part checks its pace at each step and saves the last checkpoint of a run it "
    "shortened to keep the budget",
    "a per-step hook in train()'s loop that knows the step; the loop looks this name up at every step",
    "tests/test_budget.py::test_a_slower_machine_ends_the_run_early_at_a_checkpoint_within_the_budget",
)
RUNTIME_DATASET_META = AttributeSeam(
    "lerobot.configs.policies",
    "PreTrainedConfig._runtime_dataset_meta",
    "the training dataset's metadata, where the sketch step and PamPolicy read their dataset and fps",
    "lerobot-train's make_pre_post_processors call passes no dataset metadata; make_policy leaves it here",
    "tests/test_e2e.py::test_train_eval_resume_on_keypoints",
    set_by="lerobot.policies.factory.make_policy",
)
DATASET_EPISODES = AttributeSeam(
    "lerobot.configs.default",
    "DatasetConfig.episodes",
    "the run's episode subset, which plain lerobot-train cannot tell the policy about (refused)",
    "an episode split handed to the policy",
    "tests/test_finetune.py::test_plain_lerobot_train_reads_the_subset_from_a_config_file",
)
DATASET_EVAL_SPLIT = AttributeSeam(
    "lerobot.configs.default",
    "DatasetConfig.eval_split",
    "the run's held-out share, which plain lerobot-train cannot tell the policy about (refused)",
    "an episode split handed to the policy",
    "tests/test_fast_dataset.py::test_factory_builds_fast_datasets_with_training_stats",
)
DATASET_STREAMING = AttributeSeam(
    "lerobot.configs.default",
    "DatasetConfig.streaming",
    "a streaming run is refused before anything is read",
    "a way for a policy to declare it needs every episode up front",
    "tests/test_processor.py::test_lerobot_pam_train_refuses_streaming_before_reading_anything",
)
TRAIN_RESUME = AttributeSeam(
    "lerobot.configs.train",
    "TrainPipelineConfig.resume",
    "a fine-tuned step refits its sketch statistics on the new data, a resumed one keeps them",
    "a hook telling a processor whether the run resumes",
    "tests/test_finetune.py::test_resuming_on_another_dataset_is_refused_naming_both",
)

# FastLeRobotDataset: LeRobot's reader answers one sample per query; the fast reader serves the same items
# from tensors and decodes video exactly as the reader does, with the reader's own settings.
_READER = "lerobot.datasets.dataset_reader"
_READER_INIT = f"{_READER}.DatasetReader.__init__"
_READER_TEST = "tests/test_fast_dataset.py::test_pixel_items_decode_the_same_frames"
_NO_BATCH_READ = "a batched read; the reader's settings are private"
DATASET_READER = AttributeSeam(
    "lerobot.datasets.lerobot_dataset",
    "LeRobotDataset.reader",
    "FastLeRobotDataset reads the reader's settings below",
    _NO_BATCH_READ,
    "tests/test_fast_dataset.py::test_keypoint_items_equal_lerobots_at_every_frame",
    set_by="lerobot.datasets.lerobot_dataset.LeRobotDataset.__init__",
)
READER_DELTA_INDICES = AttributeSeam(
    _READER,
    "DatasetReader.delta_indices",
    "the frame offsets of each delta-timestamp window",
    _NO_BATCH_READ,
    "tests/test_fast_dataset.py::test_keypoint_items_equal_lerobots_at_every_frame",
    set_by=_READER_INIT,
)
READER_QUERY_VIDEOS = AttributeSeam(
    _READER,
    "DatasetReader._query_videos",
    "frames decoded per item when the decoded videos exceed the frame budget",
    _NO_BATCH_READ,
    "tests/test_fast_dataset.py::test_pixel_items_decoded_per_item_when_over_the_budget",
)
READER_TOLERANCE = AttributeSeam(
    _READER, "DatasetReader._tolerance_s", "the decode tolerance", _NO_BATCH_READ, _READER_TEST, _READER_INIT
)
READER_VIDEO_BACKEND = AttributeSeam(
    _READER, "DatasetReader._video_backend", "the video backend", _NO_BATCH_READ, _READER_TEST, _READER_INIT
)
READER_RETURN_UINT8 = AttributeSeam(
    _READER,
    "DatasetReader._return_uint8",
    "whether cached frames are served as uint8 or float",
    _NO_BATCH_READ,
    "tests/test_fast_dataset.py::test_cached_float_frames_and_one_step_windows_equal_lerobots",
    set_by=_READER_INIT,
)
READER_DEPTH_UNITS = AttributeSeam(
    _READER,
    "DatasetReader._image_depth_units",
    "the stored unit of each depth image, converted as the reader converts it",
    _NO_BATCH_READ,
    "tests/test_fast_dataset.py::test_keypoint_items_equal_lerobots_at_every_frame",
    set_by=_READER_INIT,
)
DECODE_VIDEO_FRAMES = AttributeSeam(
    "lerobot.datasets.video_utils",
    "decode_video_frames",
    "each episode's frames decoded once, at the timestamps _query_videos asks for",
    "a batched read",
    _READER_TEST,
)
READER_SEAMS = (
    READER_DELTA_INDICES,
    READER_QUERY_VIDEOS,
    READER_TOLERANCE,
    READER_VIDEO_BACKEND,
    READER_RETURN_UINT8,
    READER_DEPTH_UNITS,
)

# lerobot-pam-policy-server: the 0.6.1 server refuses every policy outside a hard-coded allow-list and
# builds its servicer by module-level name, so the server swaps both names and wraps four members.
_SERVER = "lerobot.async_inference.policy_server"
_SERVER_TEST = "tests/test_policy_server.py::test_lerobots_robot_client_runs_an_episode_on_pam"
_NO_PLUGIN_SERVER = "a way to serve a third-party policy"
SUPPORTED_POLICIES = AttributeSeam(
    _SERVER,
    "SUPPORTED_POLICIES",
    'bound to LeRobot\'s list plus "pam" while serving (SendPolicyInstructions reads it at call time)',
    _NO_PLUGIN_SERVER,
    _SERVER_TEST,
)
POLICY_SERVER = AttributeSeam(
    _SERVER,
    "PolicyServer",
    "subclassed by PamPolicyServer, and bound to it while serving (serve() builds its servicer by name)",
    _NO_PLUGIN_SERVER,
    _SERVER_TEST,
)
SERVE = AttributeSeam(
    _SERVER,
    "serve.__wrapped__",
    "serve() undecorated, called with PAM's parsed config (its flags plus --rename_map, --sketch_log)",
    "a way to add server flags",
    _SERVER_TEST,
)
SERVER_SEND_POLICY_INSTRUCTIONS = AttributeSeam(
    _SERVER,
    "PolicyServer.SendPolicyInstructions",
    "wrapped: the rename map filled in, the robot's features checked at the handshake",
    "a rename map on the server; the 0.6.1 robot_client sends none",
    "tests/test_policy_server.py::test_a_checkpoint_the_robot_cannot_feed_is_refused_at_the_handshake",
)
SERVER_GET_ACTION_CHUNK = AttributeSeam(
    _SERVER,
    "PolicyServer._get_action_chunk",
    "overridden: PAM's chunk sampled as lerobot-rollout's RTC samples it, with its sketch",
    "a policy hook for the server's chunk",
    _SERVER_TEST,
)
SERVER_PREDICT_ACTION_CHUNK = AttributeSeam(
    _SERVER,
    "PolicyServer._predict_action_chunk",
    "wrapped: each chunk timed and logged, its sketch appended to --sketch_log",
    "a per-chunk log or a way to send the sketch back",
    _SERVER_TEST,
)
SERVER_IMAGE_FEATURES = AttributeSeam(
    _SERVER,
    "PolicyServer.policy_image_features",
    "overridden: the policy's cameras keyed by the robot's names (LeRobot resizes before renaming)",
    "a rename map applied before resizing",
    _SERVER_TEST,
)
SERVER_ACTIONS_PER_CHUNK = AttributeSeam(
    _SERVER,
    "PolicyServer.actions_per_chunk",
    "the client's chunk length, which PAM's chunk is cut to",
    "a policy hook for the server's chunk",
    _SERVER_TEST,
    set_by=f"{_SERVER}.PolicyServer.__init__",
)
_HISTORY_TEST = "tests/test_policy_server.py::test_each_chunk_reads_the_observations_of_its_own_control_steps"
_ONE_ROBOT_TEST = "tests/test_policy_server.py::test_a_second_robot_is_ignored_while_the_first_is_served"
SERVER_READY = AttributeSeam(
    _SERVER,
    "PolicyServer.Ready",
    "wrapped: the client that says Ready is the one served from then on",
    "a notion of which client is being served (one observation queue for all)",
    _ONE_ROBOT_TEST,
)
SERVER_SEND_OBSERVATIONS = AttributeSeam(
    _SERVER,
    "PolicyServer.SendObservations",
    "wrapped: another client's observations are drained and ignored",
    "a notion of which client is being served (one observation queue for all)",
    _ONE_ROBOT_TEST,
)
SERVER_GET_ACTIONS = AttributeSeam(
    _SERVER,
    "PolicyServer.GetActions",
    "wrapped: another client gets no actions",
    "a notion of which client is being served (one observation queue for all)",
    _ONE_ROBOT_TEST,
)
SERVER_RESET = AttributeSeam(
    _SERVER,
    "PolicyServer._reset_server",
    "wrapped: PAM's observation history is cleared with LeRobot's state",
    "a policy hook at a client's reset",
    _ONE_ROBOT_TEST,
)
_STALE_CALL_TEST = (
    "tests/test_policy_server.py::test_a_call_begun_before_another_robots_ready_changes_nothing_after_it"
)
SERVER_OBSERVATION_QUEUE = AttributeSeam(
    _SERVER,
    "PolicyServer.observation_queue",
    "an observation a call begun before another robot's Ready took from it goes back to it",
    "a notion of which client is being served (one observation queue for all)",
    _STALE_CALL_TEST,
    set_by=f"{_SERVER}.PolicyServer._reset_server",
)
SERVER_PREDICTED_TIMESTEPS = AttributeSeam(
    _SERVER,
    "PolicyServer._predicted_timesteps",
    "a timestep a stale call counted as predicted is uncounted (else the robot's next must-go never comes)",
    "a notion of which client is being served (one observation queue for all)",
    _STALE_CALL_TEST,
    set_by=f"{_SERVER}.PolicyServer._reset_server",
)
SERVER_PREDICTED_TIMESTEPS_LOCK = AttributeSeam(
    _SERVER,
    "PolicyServer._predicted_timesteps_lock",
    "held while a stale call's timestep is uncounted, as LeRobot holds it",
    "a notion of which client is being served (one observation queue for all)",
    _STALE_CALL_TEST,
    set_by=f"{_SERVER}.PolicyServer.__init__",
)
SERVER_LAST_PROCESSED_OBS = AttributeSeam(
    _SERVER,
    "PolicyServer.last_processed_obs",
    "cleared at a client's Ready: a new robot's observations are never compared with another's",
    "a reset of the similarity filter's reference when a client connects",
    _STALE_CALL_TEST,
    set_by=f"{_SERVER}.PolicyServer._predict_action_chunk",
)
SERVER_ENQUEUE_OBSERVATION = AttributeSeam(
    _SERVER,
    "PolicyServer._enqueue_observation",
    "wrapped: every received observation joins PAM's history before LeRobot filters similar ones",
    "an observation history at the control rate (the server predicts on some observations only)",
    _HISTORY_TEST,
)
SERVER_PREPROCESSOR = AttributeSeam(
    _SERVER,
    "PolicyServer.preprocessor",
    "the policy's preprocessor, run on the history's earlier observations",
    "an observation history at the control rate (the server predicts on some observations only)",
    _HISTORY_TEST,
    set_by=f"{_SERVER}.PolicyServer.SendPolicyInstructions",
)
SERVER_LEROBOT_FEATURES = AttributeSeam(
    _SERVER,
    "PolicyServer.lerobot_features",
    "the robot's features, to turn the history's raw observations into the policy's",
    "an observation history at the control rate (the server predicts on some observations only)",
    _HISTORY_TEST,
    set_by=f"{_SERVER}.PolicyServer.SendPolicyInstructions",
)
RAW_OBSERVATION_TO_OBSERVATION = AttributeSeam(
    "lerobot.async_inference.helpers",
    "raw_observation_to_observation",
    "called on the history's earlier observations, as LeRobot's server calls it on the current one",
    "an observation history at the control rate (the server predicts on some observations only)",
    _HISTORY_TEST,
)
REMOTE_RENAME_MAP = AttributeSeam(
    "lerobot.async_inference.helpers",
    "RemotePolicyConfig.rename_map",
    "filled with the server's --rename_map when the client sends none",
    "a rename map on the server; the 0.6.1 robot_client sends none",
    _SERVER_TEST,
)
REMOTE_FEATURES = AttributeSeam(
    "lerobot.async_inference.helpers",
    "RemotePolicyConfig.lerobot_features",
    "the robot's features, checked against the checkpoint's at the handshake (remote_checks)",
    "a feature check at the handshake",
    "tests/test_policy_server.py::test_a_checkpoint_the_robot_cannot_feed_is_refused_at_the_handshake",
)
SERVER_SEAMS = (
    SUPPORTED_POLICIES,
    POLICY_SERVER,
    SERVE,
    SERVER_SEND_POLICY_INSTRUCTIONS,
    SERVER_GET_ACTION_CHUNK,
    SERVER_PREDICT_ACTION_CHUNK,
    SERVER_IMAGE_FEATURES,
    SERVER_READY,
    SERVER_SEND_OBSERVATIONS,
    SERVER_GET_ACTIONS,
    SERVER_RESET,
    SERVER_ENQUEUE_OBSERVATION,
    RAW_OBSERVATION_TO_OBSERVATION,
    REMOTE_RENAME_MAP,
    REMOTE_FEATURES,
)
