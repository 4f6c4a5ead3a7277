"""Training recipes shipped with the package: ``lerobot-train --config_path`` files.

``pusht_keypoints_cpu_hour.json``: keypoint Push-T (``lerobot-pam-port-pusht --obs-type
environment_state_agent_pos --root data/pusht_keypoints``), all 206 demonstrations, 4 x 128 PAM,
batch 256, lr 3e-4 with 500 warm-up steps and a cosine decay over 7,000 steps (about 75 epochs),
the training step compiled, a checkpoint every 1,000 steps. Run it with
``--policy.use_amp=auto`` (bf16 where the CPU has native bf16, fp32 elsewhere) and ``--output_dir``;
add ``--policy.use_sketch=false`` for the action-only arm. What it reaches in how long on which CPU:
BENCHMARKS.md, "Push-T within an hour on a 2-core CPU".

``pusht_image_cpu.json``: image Push-T (``--obs-type pixels_agent_pos --root data/pusht``), all 206
demonstrations, the CPU encoder (one observation frame, 64 x 64 resize then 56 x 56 crops, ResNet18 at
width 32: 6.25x cheaper a step than the paper's on 2 AVX2 cores), the 4 x 128 PAM, batch 64, lr 3e-4
with 500 warm-up steps and a cosine over 20,000 steps (50 epochs; about 2.5 h on 2 AVX2 cores in fp32,
better than 12,000 by +0.076 coverage on the 200), a checkpoint every 2,000 steps; eager (torch.compile
does not pay on images). Run it with ``--budget_minutes=180`` where the CPU may be slower. BENCHMARKS.md,
"Image Push-T on a CPU".
"""

from pathlib import Path

RECIPES = Path(__file__).resolve().parent


def recipe_path(name: str) -> Path:
    """The path of the shipped recipe `name` (without ``.json``); an unknown name lists the shipped ones."""
    path = RECIPES / f"{name}.json"
    if not path.exists():
        shipped = sorted(p.stem for p in RECIPES.glob("*.json"))
        raise FileNotFoundError(f"No shipped recipe {name!r}; the package ships {shipped}.")
    return path
