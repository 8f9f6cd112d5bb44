"""The science package's dependencies: gymnasium only in gym_env, no plotting.

(pandas is still read by experiment.py and stats.py for their summary tables.)
"""

import subprocess
import sys
from pathlib import Path

import legibility

PACKAGE = Path(legibility.__file__).parent


def _modules() -> list[str]:
    names = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


def test_every_core_module_but_gym_env_imports_without_gymnasium_or_matplotlib():
    modules = [m for m in _modules() if m != "legibility.gym_env"]
    assert "legibility.engines.lockstep" in modules and "legibility.learner" in modules
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "print(sorted(m for m in ('gymnasium', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_gym_env_is_the_one_module_that_imports_gymnasium():
    importers = [
        path.name for path in PACKAGE.rglob("*.py") if "import gymnasium" in path.read_text(encoding="utf-8")
    ]
    assert importers == ["gym_env.py"]
    assert not any("matplotlib" in path.read_text(encoding="utf-8") for path in PACKAGE.rglob("*.py"))
