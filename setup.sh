#!/usr/bin/env bash
# Set up thrifty-study in ./.venv (Python 3.11, CPU-only torch). Safe to re-run.
set -euo pipefail
cd "$(dirname "$0")"
PY="${PYTHON:-python3.11}"
command -v "$PY" >/dev/null 2>&1 || PY=python3
"$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), "thrifty-study needs Python 3.11, found " + sys.version' 
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# torch first and pinned: pip takes the local CPU wheel (torch-2.13.0+cpu); an unpinned or
# later torch would pull a multi-GB CUDA build. Elsewhere add:
#   --index-url https://download.pytorch.org/whl/cpu
.venv/bin/pip install --quiet "torch==2.13.0"
# the sweep extra (Ray) too, so that CI tests `thrifty-study sweep`
.venv/bin/pip install --quiet -e '.[test,sweep]'
.venv/bin/python - <<'PY'
import torch
if torch.version.cuda:
    raise SystemExit(f"setup: got a CUDA build of torch ({torch.__version__}); see setup.sh")
print(f"setup: ok (torch {torch.__version__}, CPU)")
PY
