"""Which training precision suits this CPU: bf16 autocast pays only with native bf16 units.

Measured on this project's 2-vCPU machines (BENCHMARKS.md, "Precision and the CPU"): with AMX a
bf16 autocast training step is 1.3-1.4x faster than fp32; on an AVX2-only CPU (no AMX, no
avx512_bf16) it is about 10x *slower*, and a bf16 evaluation about 4x slower. So
`--policy.use_amp=true` warns on such a CPU, the benchmark drivers default to fp32 there, and the demo
evaluates a bf16-trained checkpoint in fp32 there (:func:`fp32_where_bf16_is_emulated`).

Which precision training runs in: LeRobot's ``lerobot-train`` builds its ``Accelerator`` from the
policy config's ``dtype`` where it has one (``PamConfig.dtype``, :func:`training_dtype`): with
``use_amp`` the ``amp_dtype`` (default: the device's autocast dtype, bf16 on a CPU and fp16 on CUDA,
as LeRobot's own ``use_amp`` fallback), without it None, which leaves the choice to
``accelerate launch --mixed_precision`` (default: fp32). The first training step logs the precision it
runs in, and is an error where it is not the one asked for (:func:`check_training_precision`).
"""

from __future__ import annotations

import logging
import os
import platform
from pathlib import Path

import torch

AMP_DTYPES = ("bfloat16", "float16")  # --policy.amp_dtype values
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bf16 arithmetic
SLOWDOWN_WITHOUT_NATIVE_BF16 = "about 10x slower per training step, 4x slower to evaluate"


CPUINFO = Path("/proc/cpuinfo")


def first_processor(cpuinfo: Path = CPUINFO) -> dict[str, str]:
    """The first processor's block of `cpuinfo` as {field: value} (empty where there is no such file)."""
    fields: dict[str, str] = {}
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if not key.strip():  # the first processor's block ends here
                break
            fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_flags() -> set[str]:
    """The first processor's flags from /proc/cpuinfo (empty where there is none)."""
    return set(first_processor().get("flags", "").split())


def cpu_name(cpuinfo: Path = CPUINFO) -> str:
    """The CPU's model name with its family and model numbers (`cpuinfo`), else what `platform` knows.
    The numbers tell apart CPUs a virtual machine names alike ("AMD EPYC" is Zen 1 in family 23, model 1
    and Zen 3 in family 25, model 1; a step costs 2.6x more on the first)."""
    fields = first_processor(cpuinfo)
    name = fields.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in fields and "model" in fields:
        return f"{name} (family {fields['cpu family']}, model {fields['model']})"
    return name


def onednn_isa_allows_bf16() -> bool:
    """False where ``ONEDNN_MAX_CPU_ISA`` caps oneDNN below its bf16 kernels (e.g. ``AVX2``): bf16 is emulated."""
    isa = os.environ.get("ONEDNN_MAX_CPU_ISA", "").upper()
    return not isa or isa in ("ALL", "DEFAULT") or any(level in isa for level in ("AMX", "BF16", "FP16"))


def native_bf16() -> bool:
    """True where the CPU computes bf16 natively (AMX or AVX512-BF16): bf16 autocast pays there."""
    if not onednn_isa_allows_bf16():
        return False
    if cpu_flags() & set(BF16_CPU_FLAGS):
        return True
    probes = (
        getattr(torch.cpu, "_is_amx_tile_supported", None),
        getattr(torch.cpu, "_is_avx512_bf16_supported", None),
    )
    return any(probe is not None and bool(probe()) for probe in probes)


def autocast_pays(device: str) -> bool:
    """Whether training under autocast pays on `device`: CUDA, or a CPU with native bf16 (not MPS, not an
    AVX2-only CPU). The rule of ``lerobot-pam-train --policy.use_amp=auto``."""
    return native_bf16() if device == "cpu" else device.startswith("cuda")


def warn_if_slow_bf16(use_amp: bool, device: str | None) -> bool:
    """Warn (and return True) when bf16 autocast is asked for on a CPU without native bf16."""
    if not use_amp or (device or "cpu") != "cpu" or native_bf16():
        return False
    logging.getLogger("lerobot_pam").warning(
        f"--policy.use_amp=true on a CPU without native bf16 ({cpu_name()}: no {' or '.join(BF16_CPU_FLAGS)}): "
        f"bf16 autocast is emulated there, {SLOWDOWN_WITHOUT_NATIVE_BF16} than fp32 (measured). "
        "Pass --policy.use_amp=false to lerobot-train and to lerobot-eval on this CPU: a checkpoint trained "
        "in bf16 evaluates in fp32 alike."
    )
    return True


def fp32_where_bf16_is_emulated() -> list[str]:
    """The flags that evaluate a checkpoint in fp32 on a CPU without native bf16, none elsewhere.

    A checkpoint trained with ``use_amp`` on a CPU with AMX stores ``use_amp: true``, and ``lerobot-eval``
    autocasts to bf16 wherever its config says so: emulated on an AVX2-only CPU, and slower than fp32 there.
    Where bf16 is native the checkpoint's own precision is kept, so its rows replay exactly on their CPU."""
    return [] if native_bf16() else ["--policy.use_amp=false"]


def training_dtype(use_amp: bool, amp_dtype: str | None, device: str | None) -> str | None:
    """The ``dtype`` LeRobot's trainer turns into accelerate's mixed precision (None: the launcher's choice)."""
    if not use_amp:
        return None
    if amp_dtype is not None:
        return amp_dtype
    return str(torch.get_autocast_dtype(torch.device(device or "cpu").type)).removeprefix("torch.")


def precision_in_use(device_type: str) -> str:
    """The precision a forward pass runs in here: the autocast dtype where autocast is on, else float32."""
    if not torch.is_autocast_enabled(device_type):
        return "float32"
    return str(torch.get_autocast_dtype(device_type)).removeprefix("torch.")


def check_training_precision(wanted: str | None, device_type: str) -> str:
    """Log the precision of the first training step; raise where it is not `wanted` (the config's dtype).

    E.g. fp16 on a CPU: accelerate autocasts only bf16 there, so the step would silently run in fp32.
    """
    used = precision_in_use(device_type)
    if wanted is not None and used != wanted:
        raise ValueError(
            f"PAM's config asks to train in {wanted} on {device_type} (--policy.use_amp=true"
            f"{', --policy.amp_dtype=' + wanted if wanted in AMP_DTYPES else ''}), but its first training step "
            f"runs in {used}: the training loop did not enter that autocast (accelerate autocasts only bf16 on "
            "a CPU; LeRobot's lerobot-train enters accelerate's). Ask for a precision this device trains in "
            "(--policy.amp_dtype=bfloat16 on a CPU) or train without --policy.use_amp."
        )
    logging.getLogger("lerobot_pam").info(f"PAM's first training step runs in {used} on {device_type}.")
    return used
