"""Run import code in a fresh interpreter and see which modules it loaded (boundary and py38 tests)."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Dict


def modules_after(code: str) -> Dict[str, str]:
    """Run ``code`` in a new interpreter; every module loaded then, name -> file ('' if none)."""
    script = code + (
        "\nimport json as _json, sys as _sys\n"
        "print(_json.dumps({n: getattr(m, '__file__', None) or '' for n, m in list(_sys.modules.items())}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])
