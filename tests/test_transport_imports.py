"""The transport pieces run on the car: importing them must not pull in torch or rerun."""

import subprocess
import sys
from pathlib import Path

MODULES = ("shared.keys", "shared.messages", "shared.zenoh_session", "shared.presence", "vehicle.spool",
           "vehicle.experience_sender", "vehicle.policy_subscriber", "vehicle.telemetry",
           "learner.experience_receiver", "learner.policy_publisher")


def test_transport_modules_are_torch_and_rerun_free():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in MODULES)
            + "bad = [m for m in ('torch', 'rerun') if m in sys.modules]\nassert not bad, bad\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
