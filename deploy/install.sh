#!/usr/bin/env bash
# Creates (or reuses) a virtual environment at .venv and installs mmgail into it.
# torch is pinned first: an unpinned torch would pull a multi-GB CUDA build, and
# pyproject.toml only asks for a range that the pinned CPU build satisfies.
#   MMGAIL_VENV   where the environment lives (default: .venv in the repository)
#   MMGAIL_EXTRAS extras to install (default: dev; set to "" for a runtime-only install)
#   MMGAIL_TORCH_INDEX  a package index to take torch from, e.g. PyTorch's CPU wheels
#                 https://download.pytorch.org/whl/cpu where the default index offers only the
#                 CUDA build (the public PyPI on Linux); unset: pip's configured index
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${MMGAIL_VENV:-$here/.venv}"
extras="${MMGAIL_EXTRAS-dev}"
python="${PYTHON:-python3}"

if [ ! -x "$venv/bin/python" ]; then
  echo "[install] creating virtual environment $venv"
  "$python" -m venv "$venv"
fi
pip=("$venv/bin/python" -m pip --disable-pip-version-check -q)
if ! "$venv/bin/python" -c 'import torch, sys; sys.exit(0 if torch.__version__.startswith("2.13.0") else 1)' 2>/dev/null; then
  if [ -n "${MMGAIL_TORCH_INDEX:-}" ]; then
    echo "[install] installing torch==2.13.0 from $MMGAIL_TORCH_INDEX"
    "${pip[@]}" install torch==2.13.0 --index-url "$MMGAIL_TORCH_INDEX"
  else
    echo "[install] installing torch==2.13.0 from pip's configured index"
    "${pip[@]}" install torch==2.13.0
  fi
fi
target="$here"
[ -n "$extras" ] && target="$here[$extras]"
echo "[install] installing mmgail from $here ${extras:+(extras: $extras)}"
"${pip[@]}" install -e "$target"
echo "[install] done: $venv/bin/mmgail"
