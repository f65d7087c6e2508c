"""The driver runs on a robot computer without torch: importing all of it must not pull torch in."""

from __future__ import annotations

import subprocess
import sys


def test_sim_driver_never_imports_torch() -> None:
    code = (
        "import sys, sim_driver.world, sim_driver.camera, sim_driver.robot, sim_driver.contact, sim_driver.planner, "
        "sim_driver.record, sim_driver.runner, sim_driver.report, sim_driver.demo; "
        "assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
