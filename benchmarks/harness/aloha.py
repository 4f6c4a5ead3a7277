"""gym_aloha's tasks as the ALOHA drivers name them, its reward stages, and the paper's bimanual result."""

from __future__ import annotations

GYM_TASKS = {"transfer_cube": "AlohaTransferCube-v0", "insertion": "AlohaInsertion-v0"}
STAGES = {  # gym_aloha's reward stages, 0..4
    "transfer_cube": ("none", "touched (1)", "lifted (2)", "transfer tried (3)", "transferred (4)"),
    "insertion": ("none", "both touched (1)", "both grasped (2)", "peg meets socket (3)", "inserted (4)"),
}
PAPER = "47.5% -> 75.0% (action-only -> PAM, dual-UR3 real robot, paper Table 3)"
