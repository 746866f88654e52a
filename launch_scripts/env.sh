# Sourced by the other scripts: the build environment for tch/torch-sys.
# A user who points LIBTORCH at their own libtorch is honoured; otherwise torch comes from the project venv.
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
export PATH="$VENV/bin:$PATH"
if [ -z "${LIBTORCH:-}" ]; then
  export LIBTORCH_USE_PYTORCH=1
  export PYTHON_SYS_EXECUTABLE="$VENV/bin/python"
fi
