"""`SimRobot`: a gymnasium environment behind LeRobot's `Robot` contract.

A real follower arm reads its joints and cameras in `get_observation` and writes goal positions
in `send_action`; here `send_action` runs one control step of the simulator and
`get_observation` reads the state it left. Scalar features are named `<joint>.pos` (what
lerobot-rollout routes into `observation.state`, in `observation_features` order) and the camera
is an `(H, W, 3)` uint8 feature (routed to `observation.images.<camera>`).

The simulator resets itself, with the next seed, at the first `get_observation` after the task
succeeded or `episode_length` control steps elapsed; `episodes` records each episode and
`action_times` the wall-clock time of every `send_action`, from which `summary()` gives the
achieved control rate. With `summary_path` set, that summary is written as JSON at the end of every
episode (`done` marks the finished ones: a driver can stop the robot after N) and on `disconnect`.

A Ctrl-C that lands while the simulator steps is raised when the step returns (`deferred_interrupt`):
pymunk draws Push-T's frames through cffi callbacks, and cffi prints and drops an exception raised
inside one, a KeyboardInterrupt included, so the robot client would run on past it.
"""

from __future__ import annotations

import abc
import json
import logging
import signal
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

logger = logging.getLogger(__name__)


@contextmanager
def deferred_interrupt() -> Iterator[None]:
    """Hold SIGINT for the block and deliver it, through the handler it would have met, at its end.
    Only the main thread receives signals (and may set handlers): elsewhere the block just runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if held and callable(previous):
            previous(signal.SIGINT, None)  # Python's default handler: KeyboardInterrupt, here
        elif held and previous == signal.SIG_DFL:
            signal.raise_signal(signal.SIGINT)


@dataclass
class SimEpisode:
    seed: int
    steps: int = 0
    max_reward: float = 0.0
    success: bool = False
    done: bool = False  # ended: succeeded (with reset_on_success) or ran episode_length steps


class SimRobot(Robot, abc.ABC):
    """Shared plumbing; subclasses name the joints and camera and make, read and step the env."""

    joint_names: tuple[str, ...] = ()

    def __init__(self, config):
        super().__init__(config)
        self.config = config
        self.env = None
        self._observation: Any = None  # the env's latest observation
        self._next_seed = config.seed
        self._needs_reset = False
        self.episodes: list[SimEpisode] = []  # finished and current episodes, oldest first
        self.last_info: dict = {}
        self.action_times: list[float] = []  # time.perf_counter() at each send_action

    # ------------------------------------------------------------------ subclass hooks

    @property
    @abc.abstractmethod
    def camera_shape(self) -> tuple[int, int, int]: ...

    @abc.abstractmethod
    def _make_env(self): ...

    @abc.abstractmethod
    def _joint_positions(self, observation) -> np.ndarray: ...

    @abc.abstractmethod
    def _camera_frame(self, observation) -> np.ndarray: ...

    def _clip_action(self, action: np.ndarray) -> np.ndarray:
        space = self.env.action_space
        return np.clip(action, space.low, space.high).astype(space.dtype)

    # ------------------------------------------------------------------ Robot contract

    @property
    def observation_features(self) -> dict:
        return {**{f"{name}.pos": float for name in self.joint_names}, self.config.camera: self.camera_shape}

    @property
    def action_features(self) -> dict:
        return {f"{name}.pos": float for name in self.joint_names}

    @property
    def is_connected(self) -> bool:
        return self.env is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate in simulation."""

    def configure(self) -> None:
        """Nothing to configure in simulation."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected.")
        self.env = self._make_env()
        self.reset()

    def reset(self) -> None:
        """Start a new simulated episode with the next seed (what a human does between real episodes)."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        seed, self._next_seed = self._next_seed, self._next_seed + 1
        with deferred_interrupt():
            self._observation, self.last_info = self.env.reset(seed=seed)
            self.episodes.append(SimEpisode(seed=seed))
            self._needs_reset = False

    def get_observation(self) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        if self._needs_reset:
            self.reset()
        joints = self._joint_positions(self._observation)
        observation = {
            f"{name}.pos": float(value) for name, value in zip(self.joint_names, joints, strict=True)
        }
        # A copy: MuJoCo can hand out negative-stride views, which torch.from_numpy refuses.
        observation[self.config.camera] = np.ascontiguousarray(
            self._camera_frame(self._observation), dtype=np.uint8
        ).copy()
        return observation

    def send_action(self, action: dict[str, Any]) -> dict[str, Any]:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        if self._needs_reset:  # the episode ended; the next observation starts a fresh one
            self.reset()
        vector = np.array([float(action[f"{name}.pos"]) for name in self.joint_names])
        vector = self._clip_action(vector)
        self.action_times.append(time.perf_counter())
        with deferred_interrupt():  # the step and its bookkeeping, whole
            self._observation, reward, terminated, truncated, self.last_info = self.env.step(vector)
            episode = self.episodes[-1]
            episode.steps += 1
            episode.max_reward = max(episode.max_reward, float(reward))
            episode.success = episode.success or bool(self.last_info.get("is_success", False))
            length = self.config.episode_length
            self._needs_reset = (self.config.reset_on_success and episode.success) or (
                length > 0 and episode.steps >= length
            )
            episode.done = self._needs_reset
        if episode.done:
            self.write_summary()
        return {f"{name}.pos": float(value) for name, value in zip(self.joint_names, vector, strict=True)}

    def summary(self) -> dict:
        """Episodes so far and the achieved control rate (from the send_action timestamps)."""
        intervals = np.diff(self.action_times)
        rate = {}
        if intervals.size:
            rate = {
                "achieved_hz": float(intervals.size / (self.action_times[-1] - self.action_times[0])),
                "interval_ms_median": float(np.median(intervals) * 1e3),
                "interval_ms_p90": float(np.percentile(intervals, 90) * 1e3),
                "interval_ms_max": float(intervals.max() * 1e3),
            }
        return {
            "robot": self.name,
            "actions": len(self.action_times),
            **rate,
            "episodes": [asdict(e) for e in self.episodes],
        }

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected.")
        self.env.close()
        self.env = None
        summary = self.summary()
        logger.info(
            "%s: %d actions, %.1f Hz achieved, %d episode(s), %d success(es)",
            self.name,
            summary["actions"],
            summary.get("achieved_hz", 0.0),
            len(self.episodes),
            sum(e.success for e in self.episodes),
        )
        self.write_summary(summary)

    def write_summary(self, summary: dict | None = None) -> None:
        """`summary()` to `summary_path` (when set), through a file beside it: a reader never sees half."""
        if not self.config.summary_path:
            return
        path = Path(self.config.summary_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".tmp")
        partial.write_text(json.dumps(summary or self.summary(), indent=2))
        partial.replace(path)
