"""What runs on the car (and in the simulated cars' processes): importing it must not pull in torch or rerun."""

import subprocess
import sys
from pathlib import Path

MODULES = ("shared.keys", "shared.messages", "shared.zenoh_session", "shared.presence", "shared.recipes",
           "vehicle.spool", "vehicle.experience_sender", "vehicle.policy_subscriber", "vehicle.telemetry",
           "vehicle.actor_loop", "vehicle.actor_node", "vehicle.supervisor", "kernels.cache",
           "learner.experience_receiver", "learner.policy_publisher",
           "learner.distributed")        # its simulated cars' processes import it (and no torch)


def test_transport_modules_are_torch_and_rerun_free():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in MODULES)
            + "bad = [m for m in ('torch', 'rerun') if m in sys.modules]\nassert not bad, bad\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[1],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
