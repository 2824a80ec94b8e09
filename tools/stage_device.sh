#!/usr/bin/env bash
# Stages the GPU machine's packages (../shared/device/stage.sh -> .device/1, .device/2, ...) at the
# versions this environment runs, so the lease runs the Warp that tests here and that
# tools/aot_compile.py compiled for: Warp's kernel cache is keyed by its version (a 1.20.1 cache
# entry is never read by 1.19.0). Run it from the repo root inside the project's venv.
set -euo pipefail
ver() { python -c "import importlib.metadata as m; print(m.version('$1'))"; }
pins="warp-lang==$(ver warp-lang) mujoco==$(ver mujoco) mujoco-core==$(ver mujoco-core) mujoco-warp==$(ver mujoco-warp)"
for pkg in dm-control dm-env dm-tree glfw pyopengl labmaze; do pins+=" $pkg==$(ver $pkg)"; done
echo "staging: $pins"
WARPMB_DEVICE_PKGS="$pins" bash "$(git rev-parse --show-toplevel)/../shared/device/stage.sh"
