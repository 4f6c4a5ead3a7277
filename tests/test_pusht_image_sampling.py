"""benchmarks/pusht_image_sampling.py: each inference-time setting is one lerobot-eval command, paired to ddim16."""

from __future__ import annotations

import json

import pytest
from drivers import load_driver

driver = load_driver("pusht_image_sampling")


def _checkpoint(tmp_path):
    folder = tmp_path / "pretrained_model"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    return folder


def test_each_setting_is_evaluated_once_with_its_overrides_and_paired_to_ddim16(
    tmp_path, monkeypatch, capsys
):
    commands = []

    def cached_eval(command, out, log, threads):
        commands.append(command)
        coverage = 0.5 if command[-1] == "--policy.num_inference_steps=16" else 0.6  # ddim16: 0.5
        info = {"per_task": [{"metrics": {"max_rewards": [coverage] * 4, "successes": [False] * 4}}],
                "overall": {"avg_max_reward": coverage, "pc_success": 0.0, "n_episodes": 4, "eval_s": 9.0}}  # fmt: skip
        return info, 10.0

    monkeypatch.setattr(driver, "cached_eval", cached_eval)
    results = tmp_path / "results.json"
    argv = [f"--policy.path={_checkpoint(tmp_path)}", "--name=run/pam", "--settings=ddim16,ddpm100,replan4",
            "--episodes=4", "--seed=100000", f"--results={results}", f"--out={tmp_path / 'out'}"]  # fmt: skip
    driver.main(argv)

    assert [c[-2:] for c in commands] == [
        ["--policy.sampler=ddim", "--policy.num_inference_steps=16"],
        ["--policy.sampler=ddpm", "--policy.num_inference_steps=100"],
        ["--policy.num_inference_steps=16", "--policy.n_action_steps=4"],
    ]
    assert all("--seed=100000" in c and "--eval.n_episodes=4" in c for c in commands)
    cells = json.loads(results.read_text())["run/pam"]
    assert list(cells) == ["ddim16@100000-100003", "ddpm100@100000-100003", "replan4@100000-100003"]
    table = capsys.readouterr().out
    assert "| run/pam | ddpm100 | 100000-100003 | 0.600 | 0% | +0.100 [+0.100, +0.100] | 10 |" in table
    assert "| run/pam | ddim16 | 100000-100003 | 0.500 | 0% | - | 10 |" in table


def test_an_unknown_setting_or_a_folder_without_config_exits_naming_the_fix(tmp_path):
    with pytest.raises(SystemExit, match="Unknown --settings \\['ddim8'\\]: choose from ddim16"):
        driver.parse_args([f"--policy.path={_checkpoint(tmp_path)}", "--settings=ddim16,ddim8"])
    with pytest.raises(SystemExit, match="holds no config.json: pass a pretrained_model folder"):
        driver.parse_args([f"--policy.path={tmp_path / 'nothing'}"])


@pytest.mark.parametrize(("setting", "k_lead"), [("ddim16", 2), ("lead0", 0), ("lead1_4", 4), ("lead1", 16)])
def test_the_lead_settings_give_the_papers_offsets_and_nfe(setting, k_lead):
    """Table 6's sweep: DDIM-16 with eta 0, 1/8 (the recipe), 1/4 and 1 makes K + k_lead model calls."""
    from lerobot_pam.configuration_pam import PamConfig
    from lerobot_pam.sampler import discrete_schedule

    fields = {
        flag.split("=")[0].removeprefix("--policy."): flag.split("=")[1] for flag in driver.SETTINGS[setting]
    }
    config = PamConfig(device="cpu", sampler=fields["sampler"], num_inference_steps=int(fields["num_inference_steps"]),
                       sketch_lead=float(fields.get("sketch_lead", PamConfig.sketch_lead)))  # fmt: skip
    assert config.sketch_lead_offset == k_lead
    assert len(discrete_schedule(list(range(15, -1, -1)), config.sketch_lead)) == 16 + k_lead
