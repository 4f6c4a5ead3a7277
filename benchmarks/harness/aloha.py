"""gym_aloha as the ALOHA drivers use it: task names, reward stages, the paper's bimanual result, and the
scripted demonstrations they record and audit (each step skipped when its output is there)."""

from __future__ import annotations

from pathlib import Path

from .results import read_json
from .runs import resolve_cli, run_logged, say

GYM_TASKS = {"transfer_cube": "AlohaTransferCube-v0", "insertion": "AlohaInsertion-v0"}
STAGES = {  # gym_aloha's reward stages, 0..4
    "transfer_cube": ("none", "touched (1)", "lifted (2)", "transfer tried (3)", "transferred (4)"),
    "insertion": ("none", "both touched (1)", "both grasped (2)", "peg meets socket (3)", "inserted (4)"),
}
PAPER = "47.5% -> 75.0% (action-only -> PAM, dual-UR3 real robot, paper Table 3)"
AUDITED_CONTROL_POINTS = "4,6,8,10,12,16,20,24"


def ensure_recording(root: Path, wanted: dict, cmd: list[str], message: str, log: Path, threads: int) -> dict:
    """The summary (pam_recording.json) of the lerobot-pam-record-aloha recording at `root`, first recorded
    with `cmd` (saying `message`) when there is none; one whose summary differs from `wanted` exits."""
    summary_path = root / "pam_recording.json"
    summary = read_json(summary_path)
    if summary is not None:
        if all(summary.get(k) == v for k, v in wanted.items()):
            return summary
        raise SystemExit(f"{root} holds a different recording ({summary}); choose another --work-dir.")
    say(message)
    run_logged(cmd, log, threads)
    return read_json(summary_path)


def ensure_audit(data_root: Path, out: Path, message: str, log: Path, threads: int) -> dict:
    """`out`/audit.json, the lerobot-pam-audit of the recording at `data_root`, run first (saying `message`)
    when it is not there."""
    path = out / "audit.json"
    if not path.exists():
        say(message)
        cmd = [
            resolve_cli("lerobot-pam-audit"),
            f"--dataset.root={data_root}",
            f"--num-control-points={AUDITED_CONTROL_POINTS}",
            f"--output-dir={out}",
        ]
        run_logged(cmd, log, threads)
    return read_json(path)
