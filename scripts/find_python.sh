#!/usr/bin/env bash
# Print the path of a working Python 3.12 interpreter (LeRobot 0.6 needs >= 3.12), or explain what to do.
set -u
candidates=(python3.12)
for p in "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
  [ -x "$p" ] && candidates+=("$p")
done
for c in "${candidates[@]}"; do
  if "$c" -c 'import sys, venv; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' >/dev/null 2>&1; then
    command -v "$c" 2>/dev/null || echo "$c"
    exit 0
  fi
done
echo "error: no working python3.12 found (tried: ${candidates[*]}); install Python 3.12 or set PYTHON=/path/to/python3.12" >&2
exit 1
