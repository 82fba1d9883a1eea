#!/usr/bin/env bash
# Run the test suite (sets up first if needed). Extra arguments go to pytest.
# The test files are spread over the machine's cores (at most 4 worker processes; NVS_TEST_WORKERS
# overrides, 0 runs them in this process); each file stays in one worker, so its fixtures are built once.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
bash setup.sh
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-egl}"
workers="${NVS_TEST_WORKERS:-$(( $(nproc) < 4 ? $(nproc) : 4 ))}"
if [ "$workers" -gt 1 ]; then
  exec .venv/bin/python -m pytest -q -n "$workers" --dist loadfile "$@"
fi
exec .venv/bin/python -m pytest -q "$@"
