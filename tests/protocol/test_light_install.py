"""A client only validating task and perturbation files must not pull in the simulator stack."""

from __future__ import annotations

import subprocess
import sys


def test_protocol_imports_without_mujoco_pinocchio_or_pyarrow() -> None:
    code = (
        "import sys\n"
        "import pds.protocol.task, pds.protocol.perturbation, pds.protocol.ds\n"
        "heavy = {'mujoco', 'pinocchio', 'pyarrow', 'matplotlib'} & set(sys.modules)\n"
        "print(sorted(heavy))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "[]"


def test_the_protocol_imports_no_zenoh() -> None:
    """The protocol says how to join Zenoh as plain data; sessions are opened in clients/."""
    code = (
        "import importlib, pkgutil, sys\n"
        "import pds.protocol\n"
        "for module in pkgutil.iter_modules(pds.protocol.__path__):\n"
        "    importlib.import_module(f'pds.protocol.{module.name}')\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'zenoh'))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert result.stdout.strip() == "[]"
