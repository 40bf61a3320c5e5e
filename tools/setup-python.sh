#!/usr/bin/env bash
# Creates <repo>/.venv with the pinned Python MCAP clients the tests decode recordings with
# (tools/python-requirements.txt). Idempotent: a stamp holding the requirements' hash makes a
# second run a no-op, and a changed pin reinstalls. Set PYTHON to choose the interpreter.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
venv="$repo/.venv"
req="$repo/tools/python-requirements.txt"
stamp="$venv/.ldvnav-requirements.sha256"
want="$(sha256sum "$req" | cut -d' ' -f1)"

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$venv/bin/python" ]; then
  echo "python clients up to date in $venv"
  exit 0
fi
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 10))' 2>/dev/null; then
  echo "setup-python.sh: need Python >= 3.10 ($py); set PYTHON=/path/to/python3" >&2
  exit 1
fi
# A venv copied from elsewhere or made by another interpreter can have a dangling python.
[ -x "$venv/bin/python" ] || rm -rf "$venv"
if [ ! -d "$venv" ] && ! "$py" -m venv "$venv"; then
  rm -rf "$venv"
  echo "setup-python.sh: '$py -m venv' failed; on Debian/Ubuntu install python3-venv" >&2
  exit 1
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req"
echo "$want" >"$stamp"
echo "python clients installed in $venv"
