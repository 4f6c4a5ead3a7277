"""Port Diffusion Policy's Push-T replay buffer (zarr) to a local LeRobotDataset v3.

The source is ``pusht_cchi_v7_replay.zarr`` from Chi et al.'s Diffusion Policy, the same file
the Hub's ``lerobot/pusht`` (pixels) and ``lerobot/pusht_keypoints`` (keypoints) were built from.
This module rebuilds either flavour locally with LeRobot's own writer
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``), using the Hub's
feature names, shapes, dtypes and ``names`` so that every command written for the Hub datasets
works with ``--dataset.repo_id=<repo_id> --dataset.root=<root>``.

Geometry (T keypoints, coverage, reward, success) is computed from the stored block pose
``state[:, 2:5] = (x, y, angle)`` with gym_pusht's own T shape, goal pose and success threshold.
The stored ``(x, y)`` is the position of the block body's origin (the middle of the T bar's top
edge), exactly what ``PushTEnv.add_tee(space, (x, y), angle)`` produces (angle set before
position). Replaying states through ``env.reset(options={"reset_to_state": ...})`` sets them in
the other order, rotating about the centre of gravity and misplacing the block, so it is not used.

Console script: ``lerobot-pam-port-pusht`` (see :func:`main`); ``--embedded`` rebuilds the small
subset shipped inside this package (see :func:`build_embedded_datasets`).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import os
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from lerobot_pam.scheduling import kept_scheduling

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

logger = logging.getLogger(__name__)

PIXELS = "pixels_agent_pos"
KEYPOINTS = "environment_state_agent_pos"
OBS_TYPES: tuple[str, ...] = (PIXELS, KEYPOINTS)

FPS = 10  # gym_pusht PushTEnv.metadata["render_fps"]; the demos were recorded at 10 Hz.
TASK = "Push the T-shaped block onto the T-shaped target."
IMAGE_SIZE = 96
ZARR_NAME = "pusht_cchi_v7_replay.zarr"
ZARR_ARRAYS: tuple[str, ...] = ("data/action", "data/state", "data/img", "meta/episode_ends")
ZARR_DOWNLOAD_HINT = (
    "Download https://diffusion-policy.cs.columbia.edu/data/training/pusht.zip (Diffusion Policy, "
    f"Chi et al.), unzip it and pass --zarr-path <unzipped>/pusht/{ZARR_NAME}."
)


def _default_zarr_path() -> Path:
    """``<checkout>/../shared/data/<zarr>`` in a source checkout (``src/`` layout), else ``./<zarr>``."""
    here = Path(__file__).resolve()  # <checkout>/src/lerobot_pam/datasets/pusht.py
    if here.parents[2].name == "src" and len(here.parents) > 4:
        return here.parents[4] / "shared" / "data" / ZARR_NAME
    return Path(ZARR_NAME)


DEFAULT_ZARR_PATH = _default_zarr_path()

# The embedded subset: the four shortest demonstrations (49-64 frames each, 229 frames total).
EMBEDDED_SOURCE_EPISODES: tuple[int, ...] = (60, 93, 182, 205)
EMBEDDED_DIR = Path(__file__).resolve().parent / "embedded"
EMBEDDED_REPO_IDS: dict[str, str] = {
    PIXELS: "lerobot_pam/pusht_embedded_pixels",
    KEYPOINTS: "lerobot_pam/pusht_embedded_keypoints",
}
EMBEDDED_DIRNAMES: dict[str, str] = {PIXELS: "pusht_pixels", KEYPOINTS: "pusht_keypoints"}


# ── Features (same as the Hub's lerobot/pusht and lerobot/pusht_keypoints) ─────────────────


def _motor_names(n: int) -> dict[str, list[str]]:
    """The Hub's ``names`` for 1-D float features: ``{"motors": ["motor_0", ...]}``."""
    return {"motors": [f"motor_{i}" for i in range(n)]}


def pusht_features(obs_type: str) -> dict[str, dict]:
    """LeRobot feature spec for ``obs_type``, matching the Hub dataset of that flavour."""
    check_obs_type(obs_type)
    features: dict[str, dict] = {}
    if obs_type == PIXELS:
        features["observation.image"] = {
            "dtype": "video",
            "shape": (IMAGE_SIZE, IMAGE_SIZE, 3),
            "names": ["height", "width", "channel"],
        }
    else:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (16,),
            "names": _motor_names(16),
        }
    features["observation.state"] = {"dtype": "float32", "shape": (2,), "names": _motor_names(2)}
    features["action"] = {"dtype": "float32", "shape": (2,), "names": _motor_names(2)}
    features["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    features["next.done"] = {"dtype": "bool", "shape": (1,), "names": None}
    features["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    return features


def check_obs_type(obs_type: str) -> None:
    """Raise a ``ValueError`` naming the valid choices if ``obs_type`` is not one of them."""
    if obs_type not in OBS_TYPES:
        raise ValueError(
            f"Unknown obs_type {obs_type!r}. Use {PIXELS!r} (96x96 image + agent xy, like "
            f"lerobot/pusht) or {KEYPOINTS!r} (16 T-keypoint coordinates + agent xy, like "
            "lerobot/pusht_keypoints), e.g. --obs-type environment_state_agent_pos."
        )


# ── gym_pusht geometry ─────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class PushTGeometry:
    """gym_pusht's T shape, goal region and success threshold, read from ``PushTEnv`` itself.

    Attributes:
        tee_vertices: (2, 4, 2) local vertices of the T's two rectangles (bar, stem) in the
            order ``PushTEnv.get_keypoints`` visits them (``shape.get_vertices()`` per shape).
        goal: shapely MultiPolygon of the T placed at the goal pose.
        success_threshold: coverage above which the env reports success (0.95).
    """

    tee_vertices: np.ndarray
    goal: object
    success_threshold: float


@functools.lru_cache(maxsize=1)
def pusht_geometry() -> PushTGeometry:
    """Build :class:`PushTGeometry` from a freshly reset ``gym_pusht`` ``PushTEnv``."""
    from gym_pusht.envs.pusht import PushTEnv, pymunk_to_shapely

    env = PushTEnv(obs_type="state")
    env.reset(seed=0)
    tee_vertices = np.array(  # (2 shapes, 4 vertices, xy)
        [[tuple(v) for v in shape.get_vertices()] for shape in env._block_shapes], dtype=np.float64
    )
    goal = pymunk_to_shapely(env.get_goal_pose_body(env.goal_pose), env.block.shapes)
    geometry = PushTGeometry(tee_vertices, goal, float(env.success_threshold))
    env.close()
    return geometry


def tee_world_vertices(block_pose: np.ndarray) -> np.ndarray:
    """World vertices of the T for each block pose.

    Args:
        block_pose: (N, 3) float ``(x, y, angle)`` of the block body origin, as in ``state[:, 2:5]``.

    Returns:
        (N, 2, 4, 2) float64: for every pose, the 2 rectangles x 4 vertices x (x, y), i.e.
        ``R(angle) @ v + (x, y)`` exactly as ``PushTEnv.get_keypoints`` computes it.
    """
    pose = np.asarray(block_pose, dtype=np.float64).reshape(-1, 3)  # (N, 3)
    local = pusht_geometry().tee_vertices  # (2, 4, 2)
    cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])  # (N,), (N,)
    rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (N, 2, 2)
    rotated = np.einsum("nij,svj->nsvi", rot, local)  # (N, 2, 4, 2)
    return rotated + pose[:, None, None, :2]


def tee_keypoints(block_pose: np.ndarray) -> np.ndarray:
    """gym_pusht's ``environment_state``: the T's 8 vertices flattened as ``[x0, y0, ..., x7, y7]``.

    Args:
        block_pose: (N, 3) block poses ``(x, y, angle)``.

    Returns:
        (N, 16) float64 keypoints.
    """
    vertices = tee_world_vertices(block_pose)  # (N, 2, 4, 2)
    return vertices.reshape(len(vertices), 16)


def coverage_from_vertices(vertices: np.ndarray) -> np.ndarray:
    """Fraction of the goal T covered by the block T (gym_pusht's ``_get_coverage``).

    Builds the same shapely MultiPolygon as ``pymunk_to_shapely`` (two closed rectangles),
    vectorised over frames.

    Args:
        vertices: (N, 2, 4, 2) world vertices of the block T, or (N, 16) keypoints.

    Returns:
        (N,) float64 ``intersection_area / goal_area`` in [0, 1].
    """
    import shapely

    verts = np.asarray(vertices, dtype=np.float64).reshape(-1, 2, 4, 2)  # (N, 2, 4, 2)
    rings = np.concatenate([verts, verts[:, :, :1]], axis=2)  # (N, 2, 5, 2) closed rings
    blocks = shapely.multipolygons(shapely.polygons(rings))  # (N,) MultiPolygon
    goal = pusht_geometry().goal
    return shapely.area(shapely.intersection(goal, blocks)) / goal.area


def block_coverage(block_pose: np.ndarray) -> np.ndarray:
    """Coverage (N,) of the goal for each block pose (N, 3)."""
    return coverage_from_vertices(tee_world_vertices(block_pose))


def reward_and_success(coverage: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """gym_pusht's step reward ``clip(coverage / 0.95, 0, 1)`` and success ``coverage > 0.95``.

    Args:
        coverage: (N,) coverage values.

    Returns:
        reward: (N,) float32; success: (N,) bool.
    """
    threshold = pusht_geometry().success_threshold
    coverage = np.asarray(coverage, dtype=np.float64)
    reward = np.clip(coverage / threshold, 0.0, 1.0).astype(np.float32)
    return reward, coverage > threshold


def next_step(values: np.ndarray) -> np.ndarray:
    """Shift per-frame values one step ahead within an episode, repeating the last one.

    ``next.reward[t]`` is the reward of the state reached after ``action[t]``, i.e. of frame
    ``t + 1``; the last frame has no successor and keeps its own value (as the Hub port does).

    Args:
        values: (T, ...) per-frame values of one episode.

    Returns:
        (T, ...) array with ``out[t] = values[min(t + 1, T - 1)]``.
    """
    return np.concatenate([values[1:], values[-1:]], axis=0)


# ── Reading the zarr replay buffer ─────────────────────────────────────────────────────────


@dataclass
class PushTReplay:
    """The arrays of the Diffusion Policy replay buffer that the port needs.

    Attributes:
        state: (F, 5) float32 ``agent x, agent y, block x, block y, block angle``.
        action: (F, 2) float32 target agent position.
        img: lazy zarr array (F, 96, 96, 3) float32 in 0..255 (read per episode).
        episode_ends: (E,) int64 exclusive end frame of each episode.
    """

    state: np.ndarray
    action: np.ndarray
    img: object
    episode_ends: np.ndarray

    @property
    def num_episodes(self) -> int:
        """Number of episodes E."""
        return len(self.episode_ends)

    def bounds(self, episode: int) -> tuple[int, int]:
        """``(start, end)`` frame range of ``episode`` (end exclusive)."""
        start = int(self.episode_ends[episode - 1]) if episode > 0 else 0
        return start, int(self.episode_ends[episode])


def open_replay(zarr_path: str | Path) -> PushTReplay:
    """Open the Push-T zarr, checking it exists and holds the arrays the port needs."""
    import zarr

    path = Path(zarr_path).expanduser()
    if not path.exists():
        raise FileNotFoundError(f"Push-T zarr not found at '{path}'. {ZARR_DOWNLOAD_HINT}")
    try:
        root = zarr.open(str(path), mode="r")
    except Exception as err:  # zarr raises several types for "not a zarr store"
        raise ValueError(f"'{path}' is not a readable zarr store ({err}). {ZARR_DOWNLOAD_HINT}") from err
    missing = [name for name in ZARR_ARRAYS if name not in root]
    if missing:
        raise ValueError(
            f"'{path}' lacks the Push-T arrays {missing}; expected Diffusion Policy's {ZARR_NAME} "
            f"with {list(ZARR_ARRAYS)}. {ZARR_DOWNLOAD_HINT}"
        )
    replay = PushTReplay(
        state=np.asarray(root["data/state"][:], dtype=np.float32),
        action=np.asarray(root["data/action"][:], dtype=np.float32),
        img=root["data/img"],
        episode_ends=np.asarray(root["meta/episode_ends"][:], dtype=np.int64),
    )
    if len(replay.state) != int(replay.episode_ends[-1]):
        raise ValueError(
            f"'{path}': episode_ends[-1]={replay.episode_ends[-1]} != {len(replay.state)} frames."
        )
    return replay


def select_episodes(episodes: Sequence[int] | None, num_episodes: int) -> list[int]:
    """Validate the requested source episode indices (``None`` means all, in order)."""
    if episodes is None:
        return list(range(num_episodes))
    selected = [int(ep) for ep in episodes]
    if not selected:
        raise ValueError("episodes is empty; pass None (omit --episodes) to port every episode.")
    bad = [ep for ep in selected if not 0 <= ep < num_episodes]
    if bad:
        raise ValueError(
            f"Episode indices {bad} are out of range; the zarr has episodes 0..{num_episodes - 1}."
        )
    if len(set(selected)) != len(selected):
        raise ValueError(f"Duplicate episode indices in {selected}; list each episode once.")
    return selected


def episode_frames(replay: PushTReplay, episode: int, obs_type: str) -> dict[str, np.ndarray]:
    """All per-frame feature arrays of one source episode, keyed by LeRobot feature name.

    Returns (T = episode length):
        observation.image (T, 96, 96, 3) uint8 | observation.environment_state (T, 16) float32,
        observation.state (T, 2), action (T, 2) float32,
        next.reward (T, 1) float32, next.done (T, 1) bool, next.success (T, 1) bool.
    """
    start, end = replay.bounds(episode)
    state = replay.state[start:end]  # (T, 5)
    vertices = tee_world_vertices(state[:, 2:5])  # (T, 2, 4, 2)
    reward, success = reward_and_success(coverage_from_vertices(vertices))  # (T,), (T,)
    done = np.zeros(end - start, dtype=bool)  # (T,)
    done[-1] = True
    frames: dict[str, np.ndarray] = {}
    if obs_type == PIXELS:
        frames["observation.image"] = _to_uint8(np.asarray(replay.img[start:end]), episode)
    else:
        frames["observation.environment_state"] = vertices.reshape(-1, 16).astype(np.float32)
    frames["observation.state"] = np.ascontiguousarray(state[:, :2])
    frames["action"] = replay.action[start:end]
    frames["next.reward"] = next_step(reward)[:, None]
    frames["next.done"] = done[:, None]
    frames["next.success"] = next_step(success)[:, None]
    return frames


def _to_uint8(img: np.ndarray, episode: int) -> np.ndarray:
    """(T, 96, 96, 3) float32 in 0..255 (integral values) -> uint8, refusing out-of-range data."""
    if img.min() < 0 or img.max() > 255:
        raise ValueError(f"Episode {episode}: image values outside 0..255 ({img.min()}, {img.max()}).")
    return np.rint(img).astype(np.uint8)


# ── Writing the LeRobotDataset ─────────────────────────────────────────────────────────────


def prepare_root(root: Path, overwrite: bool) -> None:
    """Make sure ``root`` can be created by ``LeRobotDataset.create`` (which needs it absent).

    An empty directory is removed; a non-empty one is an error unless ``overwrite`` is set, and
    even then only a previous LeRobot dataset (``meta/info.json`` present) is deleted.
    """
    if not root.exists():
        return
    if not root.is_dir():
        raise FileExistsError(f"--root '{root}' exists and is a file; choose a directory path.")
    if not any(root.iterdir()):
        root.rmdir()
        return
    if not overwrite:
        raise FileExistsError(
            f"Dataset root '{root}' already exists and is not empty. Pass overwrite=True "
            "(--overwrite) to replace it, or choose another --root."
        )
    if not (root / "meta" / "info.json").is_file():
        raise FileExistsError(
            f"Refusing to overwrite '{root}': it is not empty and holds no LeRobot dataset "
            "(no meta/info.json). Remove it yourself or choose another --root."
        )
    shutil.rmtree(root)


def _frame_dicts(frames: dict[str, np.ndarray]) -> Iterator[dict]:
    """Yield one ``add_frame`` dict (features + task) per time step."""
    length = len(frames["action"])
    for t in range(length):
        frame = {key: values[t] for key, values in frames.items()}
        frame["task"] = TASK
        yield frame


@contextlib.contextmanager
def writing_dataset() -> Iterator[None]:
    """What PAM's dataset writers (this porter, the ALOHA recorder) run LeRobot's writer inside: the caller's
    CPU scheduling kept (SVT-AV1, run as root, raises it to SCHED_FIFO 99), the no-op image embedding
    skipped, the libraries' per-episode chatter hidden."""
    with kept_scheduling(), _skip_noop_image_embedding(), _quiet_libraries():
        yield


@contextlib.contextmanager
def _skip_noop_image_embedding() -> Iterator[None]:
    """Skip LeRobot's per-row image embedding when a dataset has nothing to embed.

    LeRobot 0.6.1's ``DatasetWriter._save_episode_data`` calls ``io_utils.embed_images``, which
    runs ``datasets.map(embed_table_storage, batched=False)`` row by row: ~1 ms per frame even
    when no column holds images (measured here: full keypoints port 40 s with it, 11-17 s
    without). Push-T features
    have no ``image`` columns (pixels are stored as video), so the call is an identity; this
    context swaps in a version that returns the dataset unchanged in that case and defers to
    LeRobot's own function otherwise. The original is restored on exit.
    """
    from datasets.features.features import require_storage_embed
    from lerobot.datasets import dataset_writer

    original = dataset_writer.embed_images

    def embed_images(dataset):
        if any(require_storage_embed(feature) for feature in dataset.features.values()):
            return original(dataset)
        return dataset

    dataset_writer.embed_images = embed_images
    try:
        yield
    finally:
        dataset_writer.embed_images = original


@contextlib.contextmanager
def _quiet_libraries() -> Iterator[None]:
    """Hide per-episode chatter during a port: ``datasets`` progress bars, SVT-AV1's banner and
    libav's "moving the moov atom" notice (libav's level goes back to its default, INFO)."""
    import av.logging
    from datasets.utils import logging as datasets_logging

    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only
    was_enabled = datasets_logging.is_progress_bar_enabled()
    datasets_logging.disable_progress_bar()
    av.logging.set_libav_level(av.logging.WARNING)
    try:
        yield
    finally:
        av.logging.set_libav_level(av.logging.INFO)
        if was_enabled:
            datasets_logging.enable_progress_bar()


def port_pusht(
    zarr_path: str | Path,
    repo_id: str,
    root: str | Path | None,
    obs_type: str = PIXELS,
    episodes: Sequence[int] | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> LeRobotDataset:
    """Port the Push-T zarr replay buffer to a local LeRobotDataset v3.

    Args:
        zarr_path: path to Diffusion Policy's ``pusht_cchi_v7_replay.zarr``.
        repo_id: dataset id recorded in the metadata (e.g. ``"local/pusht"``).
        root: output directory; ``None`` means ``$HF_LEROBOT_HOME/<repo_id>``.
        obs_type: ``"pixels_agent_pos"`` (like lerobot/pusht) or ``"environment_state_agent_pos"``
            (like lerobot/pusht_keypoints).
        episodes: source episode indices to port, in that order (re-indexed 0..n-1);
            ``None`` ports all 206.
        overwrite: replace an existing dataset at ``root``.
        progress: show a tqdm bar over episodes.

    Returns:
        The finalized dataset, reopened for reading with LeRobot's default video backend
        (torchcodec when it loads, else PyAV).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.constants import HF_LEROBOT_HOME
    from tqdm import tqdm

    check_obs_type(obs_type)
    replay = open_replay(zarr_path)
    selected = select_episodes(episodes, replay.num_episodes)
    root = Path(root).expanduser() if root is not None else HF_LEROBOT_HOME / repo_id
    prepare_root(root, overwrite)
    pusht_geometry()  # build gym_pusht's geometry before the bar starts

    dataset = LeRobotDataset.create(
        repo_id=repo_id, fps=FPS, features=pusht_features(obs_type), root=root, use_videos=True
    )
    logger.info("Porting %d Push-T episodes (%s) from %s to %s", len(selected), obs_type, zarr_path, root)
    bar = tqdm(selected, desc=f"Porting Push-T ({obs_type})", unit="ep", disable=not progress)
    with writing_dataset():
        try:
            for episode in bar:
                for frame in _frame_dicts(episode_frames(replay, episode, obs_type)):
                    dataset.add_frame(frame)
                dataset.save_episode()
        finally:
            dataset.finalize()
    return LeRobotDataset(repo_id, root=root)


# ── Embedded subset ────────────────────────────────────────────────────────────────────────


def embedded_dataset_root(obs_type: str) -> Path:
    """Directory of the embedded Push-T subset for ``obs_type`` (inside this package)."""
    check_obs_type(obs_type)
    return EMBEDDED_DIR / EMBEDDED_DIRNAMES[obs_type]


def build_embedded_datasets(
    zarr_path: str | Path = DEFAULT_ZARR_PATH, dest: str | Path | None = None
) -> dict:
    """(Re)build the embedded subset (``EMBEDDED_SOURCE_EPISODES``) in both observation types.

    Args:
        zarr_path: the Push-T zarr.
        dest: parent directory; ``None`` writes into the package's ``datasets/embedded/``.

    Returns:
        ``{obs_type: LeRobotDataset}``.
    """
    parent = Path(dest) if dest is not None else EMBEDDED_DIR
    built = {}
    for obs_type in OBS_TYPES:
        root = parent / EMBEDDED_DIRNAMES[obs_type]
        built[obs_type] = port_pusht(
            zarr_path,
            EMBEDDED_REPO_IDS[obs_type],
            root,
            obs_type,
            list(EMBEDDED_SOURCE_EPISODES),
            overwrite=True,
        )
        _sort_stats_keys(root)
        _make_world_readable(root)
    return built


def _sort_stats_keys(root: Path) -> None:
    """Rewrite ``meta/stats.json`` with sorted keys: LeRobot's key order varies from run to run,
    which would make every regeneration of the committed files a spurious diff."""
    import json

    path = root / "meta" / "stats.json"
    stats = json.loads(path.read_text())
    path.write_text(json.dumps(stats, indent=4, sort_keys=True, ensure_ascii=False))


def _make_world_readable(root: Path) -> None:
    """chmod 0644 every file under ``root`` (LeRobot leaves its concatenated mp4 at 0600, which
    a wheel would carry into a shared install)."""
    for path in root.rglob("*"):
        if path.is_file():
            path.chmod(0o644)


# ── Command line ───────────────────────────────────────────────────────────────────────────


def _parse_episodes(text: str) -> list[int]:
    """``"0,1,2"`` -> ``[0, 1, 2]`` (argparse type)."""
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"--episodes expects comma-separated integers like 0,1,2, got {text!r}"
        ) from err


def build_parser() -> argparse.ArgumentParser:
    """Argument parser of ``lerobot-pam-port-pusht``."""
    parser = argparse.ArgumentParser(
        prog="lerobot-pam-port-pusht",
        description="Port Diffusion Policy's Push-T zarr to a local LeRobotDataset v3 "
        "(same features as lerobot/pusht or lerobot/pusht_keypoints).",
    )
    parser.add_argument(
        "--zarr-path", type=Path, default=DEFAULT_ZARR_PATH, help=f"path to {ZARR_NAME} (default %(default)s)"
    )
    parser.add_argument("--repo-id", help="dataset id, e.g. local/pusht (required unless --embedded)")
    parser.add_argument(
        "--root", type=Path, default=None, help="output dir (default $HF_LEROBOT_HOME/<repo-id>)"
    )
    parser.add_argument("--obs-type", choices=OBS_TYPES, default=PIXELS)
    parser.add_argument("--episodes", type=_parse_episodes, default=None, help="source episodes, e.g. 0,1,2")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    parser.add_argument(
        "--embedded", action="store_true", help="rebuild the package's embedded subset (both obs types)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``lerobot-pam-port-pusht``; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    if not args.embedded and not args.repo_id:
        parser.error("--repo-id is required (e.g. --repo-id local/pusht), unless --embedded is given.")
    start = time.perf_counter()
    try:
        if args.embedded:
            for obs_type, dataset in build_embedded_datasets(args.zarr_path).items():
                print(f"{obs_type}: {dataset.num_episodes} episodes, {dataset.num_frames} frames")
                print(f"  -> {dataset.root}")
        else:
            dataset = port_pusht(
                args.zarr_path, args.repo_id, args.root, args.obs_type, args.episodes, args.overwrite
            )
            print(f"Wrote {dataset.num_episodes} episodes, {dataset.num_frames} frames to {dataset.root}")
    except (FileNotFoundError, FileExistsError, ValueError) as err:
        print(f"lerobot-pam-port-pusht: error: {err}", file=sys.stderr)
        return 2
    print(f"Done in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
