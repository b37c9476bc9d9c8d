"""Creates or reuses bench/.venv with what the bench scripts import, then re-runs the calling
script inside it. Progress goes to stderr: stdout belongs to the calling script.

    import bootstrap; bootstrap.ensure()   # first lines of every bench entry script
"""
import importlib.util
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
VENV = os.path.join(HERE, ".venv")
PYTHON = os.path.join(VENV, "bin", "python")
# highway-env pinned to the version src/sim ports; torch is the large one (installed once).
REQUIREMENTS = ["highway-env==1.12.1", "numpy", "safetensors", "torch"]
MODULES = ["highway_env", "numpy", "safetensors", "torch"]


def _missing(python):
    probe = "import importlib.util, sys; print(' '.join(m for m in sys.argv[1:] if importlib.util.find_spec(m) is None))"
    out = subprocess.run([python, "-c", probe, *MODULES], capture_output=True, text=True, check=True)
    return out.stdout.split()


def ensure(needed=("numpy", "safetensors", "torch")):
    """Returns inside the venv with every module importable (re-executing there, installing
    once); where there is no venv but this interpreter has `needed` (a GPU machine's own
    PyTorch, with no network to install from), returns at once and runs there."""
    inside = os.path.realpath(sys.prefix) == os.path.realpath(VENV)
    have = not [m for m in needed if importlib.util.find_spec(m) is None]
    if not inside and not os.path.exists(PYTHON) and have:
        return
    if not os.path.exists(PYTHON):
        print(f"bench: creating {VENV}", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "venv", VENV])
    missing = _missing(PYTHON)
    if missing:
        print(f"bench: installing {' '.join(REQUIREMENTS)} into {VENV} (missing: {' '.join(missing)})",
              file=sys.stderr)
        subprocess.check_call([PYTHON, "-m", "pip", "install", "-q", *REQUIREMENTS],
                              stdout=sys.stderr)
    if not inside:
        os.execv(PYTHON, [PYTHON, *sys.argv])
