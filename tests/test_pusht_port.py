"""Tests of the Push-T porter (``lerobot_pam.datasets.pusht``) and the embedded subset.

Groups:
  * geometry against a live gym_pusht ``PushTEnv`` (block pose set on the pymunk body);
  * the embedded subset: schema, boundaries, dtypes, offline loading, video decoding,
    reward/success/keypoints recomputed independently;
  * ports into ``tmp_path`` from a small zarr synthesised from the embedded data (always run);
  * ``full_data``: the real ``../shared/data/pusht_cchi_v7_replay.zarr`` (skipped when absent).
"""

from __future__ import annotations

import json
import os
import socket
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from lerobot_pam.datasets import (
    EMBEDDED_REPO_IDS,
    EMBEDDED_SOURCE_EPISODES,
    embedded_dataset_root,
    port_pusht,
    pusht,
)

ZARR_PATH = Path(__file__).resolve().parents[1].parent / "shared/data/pusht_cchi_v7_replay.zarr"
needs_zarr = pytest.mark.skipif(not ZARR_PATH.exists(), reason=f"{ZARR_PATH} not present")

PIXELS, KEYPOINTS = pusht.PIXELS, pusht.KEYPOINTS
EMBEDDED_LENGTHS = [60, 64, 56, 49]  # lengths of source episodes 60, 93, 182, 205
MOTORS_2 = {"motors": ["motor_0", "motor_1"]}
EXPECTED_KEYS = {
    PIXELS: {"observation.image", "observation.state", "action", "next.reward", "next.done", "next.success"},
    KEYPOINTS: {
        "observation.environment_state",
        "observation.state",
        "action",
        "next.reward",
        "next.done",
        "next.success",
    },
}
DEFAULT_KEYS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


# ── helpers ────────────────────────────────────────────────────────────────────────────────


def load(obs_type: str, root: Path | None = None, repo_id: str | None = None, **kwargs):
    """LeRobotDataset of ``obs_type`` (embedded subset unless ``root`` is given), PyAV decoding."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = root if root is not None else embedded_dataset_root(obs_type)
    return LeRobotDataset(repo_id or EMBEDDED_REPO_IDS[obs_type], root=root, video_backend="pyav", **kwargs)


def columns(dataset) -> dict[str, np.ndarray]:
    """All non-video columns as numpy arrays: (N,) scalars, (N, D) vectors."""
    return dataset.hf_dataset.with_format("numpy")[:]


def poses_from_keypoints(keypoints: np.ndarray) -> np.ndarray:
    """(N, 16) gym_pusht keypoints -> (N, 3) block poses (x, y, angle).

    Keypoints 0 and 1 are the T bar's (-60, 0) and (60, 0) corners: their midpoint is the body
    origin and their direction is the body angle.
    """
    corners = np.asarray(keypoints, dtype=np.float64).reshape(-1, 8, 2)  # (N, 8, 2)
    origin = (corners[:, 0] + corners[:, 1]) / 2  # (N, 2)
    edge = corners[:, 1] - corners[:, 0]  # (N, 2)
    angle = np.mod(np.arctan2(edge[:, 1], edge[:, 0]), 2 * np.pi)  # (N,)
    return np.concatenate([origin, angle[:, None]], axis=1)


def place(env, pose, agent_xy=None) -> None:
    """Put the env's block at ``pose`` directly on the pymunk body (angle first, as add_tee)."""
    env.block.angle = float(pose[2])
    env.block.position = (float(pose[0]), float(pose[1]))
    if agent_xy is not None:
        env.agent.position = (float(agent_xy[0]), float(agent_xy[1]))
    for body in (env.agent, env.block):  # refresh the shapes' cached world vertices for drawing
        env.space.reindex_shapes_for_body(body)


def shapely_coverage(keypoints: np.ndarray) -> np.ndarray:
    """Coverage (N,) recomputed from (N, 16) keypoints one frame at a time.

    Independent of the porter's code path: each T is the union of its two rectangles (a valid
    polygon; float32 keypoints make gym_pusht's edge-sharing MultiPolygon invalid for GEOS).
    """
    import shapely
    import shapely.geometry as sg

    goal = shapely.union_all(list(pusht.pusht_geometry().goal.geoms))
    out = []
    for frame in np.asarray(keypoints, dtype=np.float64).reshape(-1, 2, 4, 2):
        block = shapely.union_all([sg.Polygon(rect) for rect in frame])
        out.append(goal.intersection(block).area / goal.area)
    return np.array(out)


def write_zarr(path: Path, state: np.ndarray, action: np.ndarray, img: np.ndarray, ends: list[int]) -> Path:
    """Write a Diffusion-Policy-layout zarr v2 store (data/{state,action,img}, meta/episode_ends)."""
    import zarr

    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    for name, values in {"data/state": state, "data/action": action, "data/img": img}.items():
        root.create_array(name, data=np.asarray(values, dtype=np.float32), chunks=(64, *values.shape[1:]))
    root.create_array("meta/episode_ends", data=np.asarray(ends, dtype=np.int64))
    return path


def decode_video(path: Path) -> np.ndarray:
    """All frames of an mp4 as (T, H, W, 3) uint8 (PyAV)."""
    import av

    with av.open(str(path)) as container:
        return np.stack([frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)])


# ── fixtures ───────────────────────────────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def network_attempts():
    """Block (and record) every internet connection for this module: loading must be offline."""
    attempts: list = []
    real_connect = socket.socket.connect

    def guarded_connect(sock, address):
        if sock.family in (socket.AF_INET, socket.AF_INET6):
            attempts.append(address)
            raise OSError(f"test_pusht_port blocks network access (tried {address})")
        return real_connect(sock, address)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(socket.socket, "connect", guarded_connect)
        yield attempts


@pytest.fixture(scope="module")
def keypoints_ds(network_attempts):
    """The embedded keypoints dataset."""
    return load(KEYPOINTS)


@pytest.fixture(scope="module")
def pixels_ds(network_attempts):
    """The embedded pixels dataset, frames decoded as uint8."""
    return load(PIXELS, return_uint8=True)


@pytest.fixture(scope="module")
def embedded(keypoints_ds, pixels_ds):
    """``{obs_type: dataset}`` for parametrised tests."""
    return {KEYPOINTS: keypoints_ds, PIXELS: pixels_ds}


@pytest.fixture(scope="module")
def pusht_env():
    """A gym_pusht env rendering 96x96 pixels (its keypoints/coverage code is obs-type independent)."""
    from gym_pusht.envs.pusht import PushTEnv

    env = PushTEnv(obs_type="pixels")
    env.reset(seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def synthetic_zarr(tmp_path_factory, keypoints_ds):
    """A 2-episode zarr in the source layout, rebuilt from embedded episodes 2 and 3.

    state = agent xy + pose recovered from the keypoints; img = the decoded embedded video.
    """
    cols = columns(keypoints_ds)
    start = EMBEDDED_LENGTHS[0] + EMBEDDED_LENGTHS[1]  # embedded episodes 2, 3 = frames 124..228
    pose = poses_from_keypoints(cols["observation.environment_state"][start:])
    state = np.concatenate([cols["observation.state"][start:], pose], axis=1)  # (105, 5)
    video = embedded_dataset_root(PIXELS) / "videos/observation.image/chunk-000/file-000.mp4"
    img = decode_video(video)[start:].astype(np.float32)  # (105, 96, 96, 3) in 0..255
    ends = [EMBEDDED_LENGTHS[2], EMBEDDED_LENGTHS[2] + EMBEDDED_LENGTHS[3]]
    path = tmp_path_factory.mktemp("zarr") / "synthetic_pusht.zarr"
    return write_zarr(path, state, cols["action"][start:], img, ends)


# ── geometry vs gym_pusht ──────────────────────────────────────────────────────────────────


def test_geometry_matches_gym_pusht_env(pusht_env):
    """Keypoints and coverage equal PushTEnv's own for random and special block poses."""
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(0, 512, 60), rng.uniform(0, 512, 60), rng.uniform(-7, 7, 60)])
    goal = pusht_env.goal_pose
    poses = np.vstack([poses, goal, goal + [8, -5, 0.1], [40.0, 40.0, 0.0]])  # (63, 3)
    keypoints, coverage = pusht.tee_keypoints(poses), pusht.block_coverage(poses)
    for pose, kp, cov in zip(poses, keypoints, coverage, strict=True):
        place(pusht_env, pose)
        np.testing.assert_allclose(np.array(pusht_env.block.position), pose[:2], atol=1e-9)
        env_kp = pusht_env.get_keypoints(pusht_env._block_shapes).flatten()
        np.testing.assert_allclose(kp, env_kp, atol=1e-9)
        assert cov == pytest.approx(pusht_env._get_coverage(), abs=1e-9)
    assert coverage[-3] == pytest.approx(1.0) and coverage[-1] == 0.0
    assert 0.3 < coverage[-2] < 0.95  # an offset pose is partial coverage, so the test discriminates


def test_reward_and_success_thresholds():
    """reward = clip(coverage / 0.95, 0, 1); success iff coverage > 0.95 (gym_pusht step())."""
    reward, success = pusht.reward_and_success(np.array([0.0, 0.475, 0.95, 0.951, 1.0]))
    np.testing.assert_allclose(reward, [0.0, 0.5, 1.0, 1.0, 1.0], atol=1e-6)
    assert success.tolist() == [False, False, False, True, True]
    assert reward.dtype == np.float32


# ── embedded subset ────────────────────────────────────────────────────────────────────────


@pytest.mark.parametrize("obs_type", [PIXELS, KEYPOINTS])
def test_embedded_schema(embedded, obs_type):
    """Feature names/shapes/dtypes/names as on the Hub (lerobot/pusht, lerobot/pusht_keypoints)."""
    meta = embedded[obs_type].meta
    assert set(meta.features) == EXPECTED_KEYS[obs_type] | DEFAULT_KEYS
    assert meta.fps == 10 and meta.info.codebase_version == "v3.0"
    assert meta.total_episodes == 4 and meta.total_frames == sum(EMBEDDED_LENGTHS)
    assert list(meta.tasks.index) == ["Push the T-shaped block onto the T-shaped target."]
    for key in ("observation.state", "action"):
        assert (meta.features[key]["dtype"], tuple(meta.features[key]["shape"])) == ("float32", (2,))
        assert meta.features[key]["names"] == MOTORS_2
    for key, dtype in (("next.reward", "float32"), ("next.done", "bool"), ("next.success", "bool")):
        assert (meta.features[key]["dtype"], tuple(meta.features[key]["shape"])) == (dtype, (1,))
    if obs_type == PIXELS:
        image = meta.features["observation.image"]
        assert (image["dtype"], tuple(image["shape"])) == ("video", (96, 96, 3))
        assert image["names"] == ["height", "width", "channel"]
        assert image["info"]["video.codec"] == "av1" and image["info"]["video.pix_fmt"] == "yuv420p"
    else:
        env_state = meta.features["observation.environment_state"]
        assert (env_state["dtype"], tuple(env_state["shape"])) == ("float32", (16,))
        assert env_state["names"] == {"motors": [f"motor_{i}" for i in range(16)]}


@pytest.mark.parametrize("obs_type", [PIXELS, KEYPOINTS])
def test_embedded_episode_boundaries(embedded, obs_type):
    """Episode ranges are contiguous, frame indices restart, done is set on each last frame only."""
    dataset = embedded[obs_type]
    episodes = dataset.meta.episodes
    assert list(episodes["length"]) == EMBEDDED_LENGTHS
    ends = np.cumsum(EMBEDDED_LENGTHS)
    assert list(episodes["dataset_to_index"]) == ends.tolist()
    assert list(episodes["dataset_from_index"]) == [0, *ends[:-1].tolist()]
    cols = columns(dataset)
    expected_episode = np.repeat(np.arange(4), EMBEDDED_LENGTHS)
    expected_frame = np.concatenate([np.arange(n) for n in EMBEDDED_LENGTHS])
    np.testing.assert_array_equal(cols["episode_index"], expected_episode)
    np.testing.assert_array_equal(cols["frame_index"], expected_frame)
    np.testing.assert_array_equal(cols["index"], np.arange(sum(EMBEDDED_LENGTHS)))
    np.testing.assert_allclose(cols["timestamp"], expected_frame / 10, atol=1e-6)
    np.testing.assert_array_equal(np.flatnonzero(cols["next.done"]), ends - 1)


@pytest.mark.parametrize("obs_type", [PIXELS, KEYPOINTS])
def test_embedded_dtypes(embedded, obs_type):
    """Stored column dtypes and shapes."""
    cols = columns(embedded[obs_type])
    n = sum(EMBEDDED_LENGTHS)
    assert cols["observation.state"].dtype == np.float32 and cols["observation.state"].shape == (n, 2)
    assert cols["action"].dtype == np.float32 and cols["action"].shape == (n, 2)
    assert cols["next.reward"].dtype == np.float32
    assert cols["next.done"].dtype == np.bool_ and cols["next.success"].dtype == np.bool_
    if obs_type == KEYPOINTS:
        assert cols["observation.environment_state"].dtype == np.float32
        assert cols["observation.environment_state"].shape == (n, 16)
    # Agent positions and targets live in the 512x512 workspace.
    assert cols["observation.state"].min() >= 0 and cols["observation.state"].max() <= 512


def test_embedded_loads_offline(keypoints_ds, pixels_ds, network_attempts):
    """Both embedded datasets opened from their package roots without touching the network."""
    assert len(keypoints_ds) == len(pixels_ds) == sum(EMBEDDED_LENGTHS)
    assert network_attempts == []


def test_embedded_images_are_uint8_and_decode(pixels_ds):
    """PyAV decodes every frame as uint8 CHW, and the video holds exactly one frame per row."""
    import torch

    frame = pixels_ds[0]["observation.image"]
    assert frame.dtype == torch.uint8
    assert tuple(frame.shape) == (3, 96, 96)
    video = embedded_dataset_root(PIXELS) / "videos/observation.image/chunk-000/file-000.mp4"
    frames = decode_video(video)
    assert frames.shape == (sum(EMBEDDED_LENGTHS), 96, 96, 3) and frames.dtype == np.uint8
    last = pixels_ds[len(pixels_ds) - 1]["observation.image"].permute(1, 2, 0).numpy()
    assert np.abs(last.astype(int) - frames[-1]).mean() < 1.0


def test_embedded_delta_timestamps_sample(network_attempts):
    """A diffusion-style sample: 2 observation steps and a 16-step action chunk."""
    deltas = {
        "observation.image": [-0.1, 0.0],
        "observation.state": [-0.1, 0.0],
        "action": [i / 10 for i in range(16)],
    }
    dataset = load(PIXELS, delta_timestamps=deltas)
    first = dataset[0]
    assert tuple(first["observation.image"].shape) == (2, 3, 96, 96)
    assert (
        first["observation.image"].dtype.is_floating_point and float(first["observation.image"].max()) <= 1.0
    )
    assert tuple(first["observation.state"].shape) == (2, 2) and tuple(first["action"].shape) == (16, 2)
    assert first["observation.image_is_pad"].tolist() == [True, False]
    assert not first["action_is_pad"].any()
    assert (first["observation.image"][0] == first["observation.image"][1]).all()  # padding repeats t=0
    last = dataset[EMBEDDED_LENGTHS[0] - 1]  # final frame of episode 0: the chunk runs past the end
    assert last["action_is_pad"].tolist() == [False] + [True] * 15
    assert network_attempts == []


def test_embedded_keypoints_are_gym_pusht_keypoints(keypoints_ds, pusht_env):
    """Stored keypoints are a rigid gym_pusht T; the env placed at that pose reports the same."""
    keypoints = columns(keypoints_ds)["observation.environment_state"].astype(np.float64)  # (229, 16)
    poses = poses_from_keypoints(keypoints)
    np.testing.assert_allclose(pusht.tee_keypoints(poses), keypoints, atol=2e-3)
    for i in range(0, len(poses), 23):
        place(pusht_env, poses[i])
        env_kp = pusht_env.get_keypoints(pusht_env._block_shapes).flatten()
        np.testing.assert_allclose(env_kp, keypoints[i], atol=2e-3)


def test_embedded_reward_and_success_follow_geometry(keypoints_ds, pixels_ds):
    """next.reward/next.success are the next frame's clip(coverage/0.95)/coverage>0.95."""
    cols = columns(keypoints_ds)
    coverage = shapely_coverage(cols["observation.environment_state"])  # (229,)
    successor = np.arange(len(coverage)) + 1
    successor[np.cumsum(EMBEDDED_LENGTHS) - 1] -= 1  # an episode's last frame keeps its own value
    expected_reward = np.clip(coverage[successor] / 0.95, 0, 1)
    np.testing.assert_allclose(cols["next.reward"], expected_reward, atol=1e-4)
    np.testing.assert_array_equal(cols["next.success"], coverage[successor] > 0.95)
    assert np.ptp(cols["next.reward"]) > 0.5  # the episodes do push the block: rewards vary
    unshifted = np.clip(coverage / 0.95, 0, 1)  # the reward of the frame itself, not the next one
    assert np.abs(cols["next.reward"] - unshifted).max() > 1e-3
    pixel_cols = columns(pixels_ds)
    for key in ("next.reward", "next.success", "next.done", "observation.state", "action"):
        np.testing.assert_array_equal(pixel_cols[key], cols[key])


def test_embedded_video_matches_gym_pusht_render(keypoints_ds, pixels_ds, pusht_env):
    """Decoded frames look like gym_pusht rendering that frame's state, not its neighbours'."""
    cols = columns(keypoints_ds)
    poses = poses_from_keypoints(cols["observation.environment_state"])
    n = len(poses)

    def render(i: int) -> np.ndarray:
        place(pusht_env, poses[i], cols["observation.state"][i])
        return pusht_env.get_obs().astype(np.float64)  # (96, 96, 3)

    for i in (0, 30, 59, 60, 150, 228):
        decoded = pixels_ds[i]["observation.image"].permute(1, 2, 0).numpy().astype(np.float64)
        own = np.abs(decoded - render(i)).mean()
        others = min(np.abs(decoded - render(j % n)).mean() for j in (i + 5, i - 5, i + 100))
        assert own < 1.5, (i, own)
        assert own < 0.8 * others, (i, own, others)


def test_embedded_files_are_packaged_and_small():
    """Everything lives under datasets/embedded/ (the package-data glob), well under 5 MB."""
    files = [p for p in pusht.EMBEDDED_DIR.rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    assert sum(p.stat().st_size for p in files) < 2_000_000
    for obs_type in (PIXELS, KEYPOINTS):
        info = json.loads((embedded_dataset_root(obs_type) / "meta/info.json").read_text())
        assert info["total_episodes"] == len(EMBEDDED_SOURCE_EPISODES)


# ── porting into tmp_path (synthetic zarr: always runs) ────────────────────────────────────


def test_port_two_episodes_keypoints(tmp_path, synthetic_zarr, keypoints_ds):
    """A 2-episode keypoints port reproduces the embedded episodes it was synthesised from."""
    out = port_pusht(synthetic_zarr, "test/kp", tmp_path / "kp", KEYPOINTS, progress=False)
    assert out.meta.total_episodes == 2 and list(out.meta.episodes["length"]) == EMBEDDED_LENGTHS[2:]
    got, ref = columns(out), columns(keypoints_ds)
    start = EMBEDDED_LENGTHS[0] + EMBEDDED_LENGTHS[1]
    np.testing.assert_allclose(
        got["observation.environment_state"], ref["observation.environment_state"][start:], atol=2e-3
    )
    np.testing.assert_allclose(got["next.reward"], ref["next.reward"][start:], atol=1e-4)
    np.testing.assert_array_equal(got["action"], ref["action"][start:])
    np.testing.assert_array_equal(np.flatnonzero(got["next.done"]), [55, 104])


def test_port_two_episodes_pixels(tmp_path, synthetic_zarr):
    """A pixels port writes a decodable uint8 video matching the source images, in order, and leaves the
    process's scheduling as it found it (run as root, SVT-AV1 raises it to SCHED_FIFO 99)."""
    scheduling = os.sched_getscheduler(0), os.sched_getparam(0)
    out = port_pusht(synthetic_zarr, "test/px", tmp_path / "px", PIXELS, episodes=[1, 0], progress=False)
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == scheduling
    assert list(out.meta.episodes["length"]) == [EMBEDDED_LENGTHS[3], EMBEDDED_LENGTHS[2]]  # reordered
    source = pusht.open_replay(synthetic_zarr)
    decoded = decode_video(tmp_path / "px/videos/observation.image/chunk-000/file-000.mp4")
    expected = np.concatenate([np.asarray(source.img[56:105]), np.asarray(source.img[0:56])])
    assert decoded.shape == expected.shape
    assert np.abs(decoded - expected).mean() < 2.0
    assert np.abs(decoded[1:] - expected[:-1]).mean() > np.abs(decoded - expected).mean()  # no frame shift
    np.testing.assert_array_equal(columns(out)["observation.state"][:49], source.state[56:105, :2])


def test_cli_main_and_console_script(tmp_path, synthetic_zarr, capsys):
    """``main()`` ports with --episodes and reports errors with exit code 2; the script is declared."""
    argv = ["--zarr-path", str(synthetic_zarr), "--repo-id", "test/cli", "--root", str(tmp_path / "cli")]
    assert pusht.main([*argv, "--obs-type", KEYPOINTS, "--episodes", "1"]) == 0
    assert json.loads((tmp_path / "cli/meta/info.json").read_text())["total_frames"] == EMBEDDED_LENGTHS[3]
    assert pusht.main([*argv, "--obs-type", KEYPOINTS]) == 2  # exists, no --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert pusht.main([*argv, "--obs-type", KEYPOINTS, "--overwrite"]) == 0
    assert json.loads((tmp_path / "cli/meta/info.json").read_text())["total_episodes"] == 2
    scripts = {ep.name: ep.value for ep in metadata.entry_points(group="console_scripts")}
    assert scripts.get("lerobot-pam-port-pusht") == "lerobot_pam.datasets.pusht:main"


# ── error handling ─────────────────────────────────────────────────────────────────────────


def test_missing_zarr_names_path_and_fix(tmp_path):
    missing = tmp_path / "nowhere.zarr"
    with pytest.raises(FileNotFoundError, match="--zarr-path") as err:
        port_pusht(missing, "test/x", tmp_path / "out", KEYPOINTS)
    assert str(missing) in str(err.value)
    assert not (tmp_path / "out").exists()


def test_zarr_without_pusht_arrays(tmp_path):
    import zarr

    path = tmp_path / "other.zarr"
    zarr.open_group(str(path), mode="w", zarr_format=2).create_array("data/action", data=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="data/state"):
        port_pusht(path, "test/x", tmp_path / "out", KEYPOINTS)


def test_wrong_obs_type_lists_choices(tmp_path, synthetic_zarr, capsys):
    with pytest.raises(ValueError, match="environment_state_agent_pos") as err:
        port_pusht(synthetic_zarr, "test/x", tmp_path / "out", "keypoints")
    assert "'keypoints'" in str(err.value) and PIXELS in str(err.value)
    with pytest.raises(SystemExit):
        pusht.main(["--repo-id", "test/x", "--obs-type", "keypoints"])
    assert "invalid choice" in capsys.readouterr().err


def test_bad_episode_indices(tmp_path, synthetic_zarr):
    with pytest.raises(ValueError, match=r"0\.\.1"):
        port_pusht(synthetic_zarr, "test/x", tmp_path / "out", KEYPOINTS, episodes=[0, 7])
    with pytest.raises(SystemExit):
        pusht.main(["--repo-id", "test/x", "--episodes", "0,a"])


def test_existing_root_is_not_clobbered(tmp_path, synthetic_zarr):
    """A non-empty root needs overwrite=True, and overwrite only ever deletes a LeRobot dataset."""
    root = tmp_path / "precious"
    root.mkdir()
    (root / "keep.txt").write_text("user data")
    with pytest.raises(FileExistsError, match="overwrite"):
        port_pusht(synthetic_zarr, "test/x", root, KEYPOINTS)
    with pytest.raises(FileExistsError, match="no meta/info.json"):
        port_pusht(synthetic_zarr, "test/x", root, KEYPOINTS, overwrite=True)
    assert (root / "keep.txt").read_text() == "user data"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert (
        port_pusht(synthetic_zarr, "test/x", empty, KEYPOINTS, episodes=[1], progress=False).num_frames == 49
    )


# ── the real zarr (full_data) ──────────────────────────────────────────────────────────────


@pytest.mark.full_data
@needs_zarr
def test_embedded_is_reproducible_from_source(tmp_path, keypoints_ds):
    """Re-porting two embedded source episodes gives exactly the committed data."""
    out = port_pusht(
        ZARR_PATH, "test/real2", tmp_path / "real2", KEYPOINTS, episodes=[205, 60], progress=False
    )
    got, ref = columns(out), columns(keypoints_ds)
    ref_rows = np.r_[np.arange(180, 229), np.arange(0, 60)]  # embedded episodes 3 (src 205) and 0 (src 60)
    for key in (
        "observation.environment_state",
        "observation.state",
        "action",
        "next.reward",
        "next.success",
    ):
        np.testing.assert_array_equal(got[key], ref[key][ref_rows], err_msg=key)
    replay = pusht.open_replay(ZARR_PATH)
    start, end = replay.bounds(205)
    np.testing.assert_array_equal(got["action"][:49], replay.action[start:end])
    assert [replay.bounds(e)[1] - replay.bounds(e)[0] for e in EMBEDDED_SOURCE_EPISODES] == EMBEDDED_LENGTHS


@pytest.mark.full_data
@needs_zarr
def test_stored_pose_is_body_origin(pusht_env):
    """The zarr's block pose renders its own stored image when set angle-then-position (add_tee),
    and not when replayed position-then-angle (reset_to_state's order)."""
    import zarr

    root = zarr.open(str(ZARR_PATH), mode="r")
    for i in (0, 5000, 25649):
        state = np.asarray(root["data/state"][i], dtype=np.float64)
        image = np.asarray(root["data/img"][i], dtype=np.float64)
        place(pusht_env, state[2:5], state[:2])
        assert np.abs(pusht_env.get_obs() - image).mean() < 0.5
        pusht_env.block.angle = 0.0
        pusht_env.block.position = tuple(state[2:4])
        pusht_env.block.angle = float(state[4])  # rotates about the centre of gravity instead
        pusht_env.space.reindex_shapes_for_body(pusht_env.block)
        assert np.abs(pusht_env.get_obs() - image).mean() > 1.5


@pytest.mark.full_data
@needs_zarr
def test_full_keypoints_port(tmp_path):
    """All 206 episodes / 25650 frames, keypoints and actions equal the source geometry."""
    out = port_pusht(ZARR_PATH, "test/full", tmp_path / "full", KEYPOINTS, progress=False)
    assert out.meta.total_episodes == 206 and out.meta.total_frames == 25650 and len(out) == 25650
    replay = pusht.open_replay(ZARR_PATH)
    np.testing.assert_array_equal(np.cumsum(out.meta.episodes["length"]), replay.episode_ends)
    cols = columns(out)
    np.testing.assert_array_equal(cols["action"], replay.action)
    np.testing.assert_array_equal(cols["observation.state"], replay.state[:, :2])
    expected = pusht.tee_keypoints(replay.state[:, 2:5]).astype(np.float32)
    np.testing.assert_allclose(cols["observation.environment_state"], expected, atol=1e-4)
    np.testing.assert_array_equal(np.flatnonzero(cols["next.done"]), replay.episode_ends - 1)
    assert 0.85 < cols["next.reward"].max() < 1.0 and not cols["next.success"].any()  # no demo hits 95%
