"""`lerobot-pam-export`: an inference-only copy of a PAM checkpoint, half the size.

A training checkpoint holds two copies of the weights: the trained ones and their EMA
(`average.*`), which is what evaluation runs. The export keeps only the EMA weights, stored
as the model's own (`use_ema=false`), with the same pre/post processors. Inference is
unchanged, call for call: `lerobot-eval --policy.path=<export>` gives the same actions as the
source checkpoint with the same seeds. To fine-tune an export with EMA again, pass
`--policy.use_ema=true`: the average starts from the export's weights at step 0, as fine-tuning the
source checkpoint does (`PamPolicy.restart_average`).

    lerobot-pam-export --policy.path=outputs/train/checkpoints/last/pretrained_model --output-dir=pam_ema
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
from pathlib import Path

from lerobot_pam.modeling_pam import PamPolicy
from lerobot_pam.policy_guards import CHECKSUM_KEY

PROCESSOR_PREFIXES = ("policy_preprocessor", "policy_postprocessor")
PROVENANCE_FILE = "export.json"


def processor_files(checkpoint: Path) -> list[Path]:
    """The saved processor pipelines (json) and their state (safetensors)."""
    return sorted(path for path in checkpoint.iterdir() if path.name.startswith(PROCESSOR_PREFIXES))


def without_paths(pipeline: dict) -> dict:
    """A saved pipeline config without the dataset folder older PAM sketch steps recorded (`dataset_root`)."""
    steps = [
        {**step, "config": {k: v for k, v in step.get("config", {}).items() if k != "dataset_root"}}
        if "config" in step
        else step
        for step in pipeline.get("steps", [])
    ]
    return {**pipeline, "steps": steps}


def inference_only(policy: PamPolicy) -> PamPolicy:
    """A policy with use_ema=false whose weights are `policy`'s inference (EMA) weights."""
    config = copy.deepcopy(policy.config)
    config.use_ema = False
    exported = PamPolicy(config)
    exported.model.load_state_dict(policy.inference_model.state_dict())
    exported.ema_step.copy_(policy.ema_step)
    return exported.eval()


def export(checkpoint: str | Path, output_dir: str | Path) -> Path:
    """Write the inference-only copy of `checkpoint` (a pretrained_model folder) to `output_dir`."""
    checkpoint, output_dir = Path(checkpoint), Path(output_dir)
    if not (checkpoint / "config.json").exists():
        raise SystemExit(
            f"{checkpoint} is not a checkpoint folder (no config.json); pass .../pretrained_model."
        )
    processors = processor_files(checkpoint)
    if not processors:
        raise SystemExit(
            f"{checkpoint} has no saved processors (policy_preprocessor*.json); export a checkpoint "
            "written by lerobot-train."
        )
    if output_dir.exists() and any(output_dir.iterdir()):
        raise SystemExit(f"{output_dir} is not empty; pass --output-dir to a new folder or delete it.")
    policy = PamPolicy.from_pretrained(str(checkpoint))
    had_ema = policy.average is not None
    exported = inference_only(policy)
    exported.config.pretrained_path = None  # no folder of this machine travels with the export
    output_dir.mkdir(parents=True, exist_ok=True)
    exported.save_pretrained(output_dir)
    for path in processors:
        pipeline = json.loads(path.read_text()) if path.suffix == ".json" else None
        if (
            pipeline is not None and without_paths(pipeline) != pipeline
        ):  # an older step's dataset folder: drop it
            (output_dir / path.name).write_text(json.dumps(without_paths(pipeline), indent=2) + "\n")
        else:
            shutil.copy2(path, output_dir / path.name)
    provenance = {
        "source": "/".join(checkpoint.resolve().parts[-4:]),
        "optimizer_steps": int(exported.ema_step),
        "weights": "EMA" if had_ema else "trained (the source had no EMA)",
        "source_weights_sha256": _checksum(checkpoint / "model.safetensors"),
    }
    (output_dir / PROVENANCE_FILE).write_text(json.dumps(provenance, indent=2) + "\n")
    return output_dir


def _checksum(model_file: Path) -> str | None:
    from safetensors import safe_open

    with safe_open(model_file, "pt") as handle:
        return (handle.metadata() or {}).get(CHECKSUM_KEY)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-pam-export", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--policy.path", dest="policy_path", type=Path, required=True, help="a PAM pretrained_model folder"
    )
    parser.add_argument("--output-dir", type=Path, required=True)
    args = parser.parse_args(argv)
    output_dir = export(args.policy_path, args.output_dir)
    source_mb = (args.policy_path / "model.safetensors").stat().st_size / 1e6
    export_mb = (output_dir / "model.safetensors").stat().st_size / 1e6
    print(
        f"wrote {output_dir}: model.safetensors {export_mb:.1f} MB (source {source_mb:.1f} MB); "
        f"evaluate it with lerobot-eval --policy.path={output_dir}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
