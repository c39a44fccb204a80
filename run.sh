#!/usr/bin/env bash
# One entry point for a fresh machine with Python 3.11:
#   bash run.sh reproduce [args]   reproduce the paper's figures (results/paper/)
#   bash run.sh test [args]        run the test suite (python -m pytest, one worker per
#                                  core up to 4, a test file per worker; -n 0: one process)
#   bash run.sh bench [args]       run the benchmarks (results/bench.md)
#   bash run.sh readme [args]      rewrite the README's result blocks from results/
# The first call creates .venv and installs the package with its test extras.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
  .venv/bin/python -m pip install -q --upgrade pip
fi
if ! .venv/bin/python -c "import jaxshield, pytest, xdist, gymnasium" >/dev/null 2>&1; then
  .venv/bin/python -m pip install -q -e ".[test]"
fi
cmd=${1:-test}
shift || true
case "$cmd" in
  reproduce) exec .venv/bin/python experiments/reproduce_paper.py "$@" ;;
  test)
    workers=$(.venv/bin/python -c "import os; print(min(4, len(os.sched_getaffinity(0))
      if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1))")
    exec .venv/bin/python -m pytest -n "$workers" --dist loadfile "$@" ;;
  bench) exec .venv/bin/python -m jaxshield bench "$@" ;;
  readme) exec .venv/bin/python experiments/update_readme.py "$@" ;;
  *) echo "run.sh: unknown command '$cmd' (use reproduce, test, bench or readme)" >&2; exit 2 ;;
esac
