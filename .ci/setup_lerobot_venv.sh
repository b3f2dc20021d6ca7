#!/usr/bin/env bash
# Creates (or checks) a separate Python 3.12 venv holding LeRobot 0.6.1 with the pi0.5 policy and
# dataset extras, at $LEROBOT_VENV (default .venv-lerobot, relative to the repository root).
# It is kept apart from the JAX venv because lerobot pins numpy < 2.3 and transformers < 5.6.
# Idempotent: a venv whose lerobot already reports 0.6.1 and imports PI05Policy and
# LeRobotDataset is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${LEROBOT_VENV:-.venv-lerobot}"
LEROBOT_VERSION=0.6.1
export PYENV_VERSION="${PYENV_VERSION:-3.12.1}"

probe() {
    "$VENV/bin/python" - <<PY
import importlib.metadata
assert importlib.metadata.version("lerobot") == "$LEROBOT_VERSION", importlib.metadata.version("lerobot")
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.pi05.modeling_pi05 import PI05Policy
import av, transformers
print("lerobot venv ok:", "$VENV", "transformers", transformers.__version__)
PY
}

if [ -x "$VENV/bin/python" ] && probe 2>/dev/null; then
    exit 0
fi
if [ ! -x "$VENV/bin/python" ]; then
    python3.12 -m venv "$VENV"
fi
"$VENV/bin/python" -c 'import sys; assert sys.version_info[:2] == (3, 12), sys.version'
"$VENV/bin/python" -m pip install -q "lerobot[pi,dataset]==$LEROBOT_VERSION" "av>=14"
probe
