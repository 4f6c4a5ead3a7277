#!/usr/bin/env bash
# Wheels the device machine lacks for benchmarks/gpu_protocol.py (it has PyTorch, numpy, pandas,
# pyarrow, huggingface-hub, accelerate, opencv-headless, ... but none of LeRobot's own stack).
# Versions are those of this repo's .venv. Two folders, because one device call carries at most
# 64 MiB (.whl/ is gitignored): .whl/pam_a (PyAV, ~40 MB) and .whl/pam_b (the rest, ~25 MB). Run from the repo root.
# Add zarr + numcodecs (+ donfig, google-crc32c) to B only if the device must port the zarr itself.
# `bash benchmarks/gpu_protocol_wheels.sh aloha` adds the MuJoCo stack of bench_aloha_state.py (camera
# ALOHA on the GPU, BENCHMARKS.md "Bimanual from cameras"): .whl/pam_c (dm_control, 56 MB), .whl/pam_d (~20 MB).
set -euo pipefail
cd "$(dirname "$0")/.."
version() { .venv/bin/python -c "import importlib.metadata as m; print(m.version('$1'))"; }
download() {
  local dest=$1; shift
  mkdir -p "$dest"
  local specs=()
  for name in "$@"; do specs+=("$name==$(version "$name")"); done
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    --platform manylinux1_x86_64 -d "$dest" "${specs[@]}"
}
download .whl/pam_a av
download .whl/pam_b pygame lerobot draccus mergedeep toml datasets dill multiprocess diffusers importlib-metadata \
  gymnasium farama-notifications gym-pusht pymunk cffi pycparser shapely termcolor jsonlines
if [[ "${1:-}" == aloha ]]; then  # bench_aloha_state.py's stack: dm_control alone is 56 MB, so its own folder
  download .whl/pam_c dm-control
  download .whl/pam_d mujoco gym-aloha dm-env dm-tree labmaze lxml glfw pyopengl absl-py etils imageio pyparsing protobuf
  du -sh .whl/pam_c .whl/pam_d
fi
du -sh .whl/pam_a .whl/pam_b
