"""The shipped converged checkpoints: they load offline and reproduce their benchmark rows.

Every folder under benchmarks/checkpoints/ (and the copy inside the package, which the demo
evaluates) holds an EMA-only export and a reproduce.json with the `lerobot-eval` command of its
row and the per-episode values that row was computed from.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_pam.checkpoints import CONVERGED_PUSHT, shipped_checkpoint
from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.precision import cpu_flags, fp32_where_bf16_is_emulated, native_bf16

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
RESULTS = ROOT / "benchmarks" / "results" / "converged_pusht.json"
SHIPPED = sorted(
    path.parent for path in (ROOT / "benchmarks" / "checkpoints" / "pusht_keypoints").glob("*/reproduce.json")
)
FIRST_BATCH = 10  # the benchmark evaluates in batches of 10: its first batch replays exactly on its own
# The rows were measured with bf16 autocast on AMX. Another CPU rounds bf16 (and even fp32) differently, and
# Push-T's contacts grow a 1-ulp difference into another trajectory: there the replay is statistical, not exact.
SAME_KERNELS = "amx_bf16" in cpu_flags() and native_bf16()  # AMX, and oneDNN not capped below it
CONVERGED_MARGIN = (
    0.1  # a 10-episode mean of a converged policy, elsewhere: within 0.1 of the row's (untrained: ~0.1)
)


def reproduce_of(folder: Path) -> dict:
    return json.loads((folder / "reproduce.json").read_text())


def test_the_package_ships_a_converged_pusht_checkpoint():
    folder = shipped_checkpoint()
    policy = PamPolicy.from_pretrained(folder)
    assert policy.average is None and policy.config.use_sketch  # EMA weights stored as the model's own
    assert (folder / "model.safetensors").stat().st_size < 10e6
    expected = reproduce_of(folder)["rows"]["ddim16"]["expected"]
    assert expected["n"] == 50 and len(expected["max_rewards"]) == 50
    with pytest.raises(FileNotFoundError, match="No shipped checkpoint 'nope'.*" + CONVERGED_PUSHT):
        shipped_checkpoint("nope")


@pytest.mark.parametrize("folder", SHIPPED, ids=[path.name for path in SHIPPED])
def test_shipped_rows_are_the_benchmark_results(folder):
    reproduce = reproduce_of(folder)
    _, arm, seed = reproduce["run"].replace("seed ", "").split("/")
    record = json.loads(RESULTS.read_text())["runs"][arm][seed]
    final = record["ddim16"][str(reproduce["step"])]
    assert reproduce["rows"]["ddim16"]["expected"]["max_rewards"] == final["max_rewards"]
    assert f"--policy.path={folder.relative_to(ROOT)}" in reproduce["rows"]["ddim16"]["eval_command"]
    assert PamPolicy.from_pretrained(folder).average is None


def test_the_packaged_checkpoint_is_one_of_the_benchmark_checkpoints():
    packaged = (shipped_checkpoint() / "model.safetensors").read_bytes()
    matches = [folder.name for folder in SHIPPED if (folder / "model.safetensors").read_bytes() == packaged]
    assert matches == ["pam_seed0"]


@pytest.mark.slow
def test_lerobot_eval_on_the_packaged_checkpoint_replays_the_rows_first_batch(tmp_path):
    folder = shipped_checkpoint()
    row = reproduce_of(folder)["rows"]["ddim16"]
    args = shlex.split(row["eval_command"])[1:]
    args = [a for a in args if not a.startswith(("--policy.path=", "--output_dir=", "--eval.n_episodes="))]
    assert f"--eval.batch_size={FIRST_BATCH}" in args
    cmd = [
        str(BIN / "lerobot-eval"),
        f"--policy.path={folder}",
        f"--output_dir={tmp_path / 'eval'}",
        f"--eval.n_episodes={FIRST_BATCH}",
        *args,
        *fp32_where_bf16_is_emulated(),  # a statistical replay there in any case, 2x faster in fp32
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=900, env=env)
    assert result.returncode == 0, result.stderr[-4000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    (task,) = info["per_task"]
    expected = row["expected"]["max_rewards"][:FIRST_BATCH]
    if SAME_KERNELS:
        assert task["metrics"]["max_rewards"] == pytest.approx(expected, abs=1e-9)
    else:
        assert len(task["metrics"]["max_rewards"]) == FIRST_BATCH
        mean, wanted = sum(task["metrics"]["max_rewards"]) / FIRST_BATCH, sum(expected) / FIRST_BATCH
        assert mean >= wanted - CONVERGED_MARGIN, (
            f"{mean:.3f} on this CPU vs the row's {wanted:.3f} (measured on AMX)"
        )


def test_the_demo_films_the_best_evaluated_episode():
    from lerobot_pam.demo import best_episode_seed

    info = {"per_task": [{"metrics": {"max_rewards": [0.2, 0.97, 0.5]}}]}
    assert best_episode_seed(info, 100000) == (100001, 0.97)
