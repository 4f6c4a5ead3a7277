"""The machine a run is keyed by: its CPU kind and the precision `--policy.use_amp=auto` picks there."""

from __future__ import annotations

import os

from lerobot_pam.precision import autocast_pays, cpu_flags


def cpu_tag() -> str:
    """A short name of the CPU kind: its bf16 units, and a oneDNN ISA cap where one is set."""
    flags = cpu_flags()
    tag = "amx" if "amx_bf16" in flags else "avx512bf16" if "avx512_bf16" in flags else "avx2"
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA")
    return f"{tag}_capped_{cap.lower()}" if cap else tag


def auto_precision() -> str:
    """What `--policy.use_amp=auto` picks on this CPU (the rule lerobot-pam-train applies): bf16 or fp32."""
    return "bf16" if autocast_pays("cpu") else "fp32"
