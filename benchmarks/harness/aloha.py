"""gym_aloha's tasks as the ALOHA drivers name them, and its reward stages."""

from __future__ import annotations

GYM_TASKS = {"transfer_cube": "AlohaTransferCube-v0", "insertion": "AlohaInsertion-v0"}
STAGES = {  # gym_aloha's reward stages, 0..4
    "transfer_cube": ("none", "touched (1)", "lifted (2)", "transfer tried (3)", "transferred (4)"),
    "insertion": ("none", "both touched (1)", "both grasped (2)", "peg meets socket (3)", "inserted (4)"),
}
PAPER = "47.5% -> 75.0% (action-only -> PAM, dual-UR3 real robot, paper Table 3)"


def stage_counts(max_rewards: list[float]) -> list[int]:
    """Episodes per furthest reward stage 0..4 (an episode's max reward is its stage)."""
    counts = [0] * 5
    for reward in max_rewards:
        counts[int(round(reward))] += 1
    return counts
