"""Child Python processes of the tests: the installed package plus this tests/ folder (for ``harness``).

The package itself is installed (editable), so children need nothing for ``optislip``; only a child that
imports test machinery (``harness.*`` or a test module) gets the tests folder on its PYTHONPATH — through
the environment, never through sys.path edits in code.
"""

from __future__ import annotations

import os
from pathlib import Path

TESTS_DIR = Path(__file__).resolve().parents[1]


def child_env() -> dict[str, str]:
    """This process's environment with the tests folder prepended to PYTHONPATH."""
    extra = os.environ.get("PYTHONPATH", "")
    return dict(os.environ, PYTHONPATH=str(TESTS_DIR) + (os.pathsep + extra if extra else ""))
