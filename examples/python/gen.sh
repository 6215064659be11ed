#!/usr/bin/env bash
# Generate Python stubs for bevvlm.v1 from ../../proto into ./_gen (git-ignored).
# bevvlm_client.py runs the same step by itself when the stubs are missing or older than the
# .proto files; run this to regenerate explicitly.
#   PYTHON=.venv/bin/python ./gen.sh
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
PYTHON=${PYTHON:-python3}
exec "$PYTHON" "$HERE/bevvlm_client.py" --generate-only
