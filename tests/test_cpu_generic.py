"""Unlike machines: the compiled kernels give the same bits when compiled for a generic x86-64.

numba compiles the pneumatic kernel and the native physics loop for the host CPU (AVX, FMA, ...).
A cluster mixes CPUs, so the same steps compiled for plain x86-64 (NUMBA_CPU_NAME=generic, which
also drops every optional feature) must give bit-identical readings, torques and actuator states.
Each side runs in its own process; the generic one compiles into a cache directory of its own.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Lower the robot, hold a wobbling pose, push it once: every tick's readings, torques and actuator
# state go into one digest. Prints the digest, the loop used and the target numba compiled for.
SCRIPT = """
import hashlib, json
import numpy as np
import numba
from demewalk.common.config import RunConfig
from demewalk.common.robot import N_JOINTS, joints_to_actuators
from demewalk.common.trajectories import standing_pose
from demewalk.worker.world import World

cfg = RunConfig()
q0 = standing_pose(cfg.trajectory)
h = hashlib.sha256()
with World(cfg.world, cfg.pneumatics) as w:
    w.place(q0, height_m=0.02)
    w.set_command(joints_to_actuators(q0))
    w.lower(0.2)
    for i in range(150):
        if i == 100:
            w.push(np.array([30.0, -20.0, 0.0]), 0.05)
        m = w.measure()
        w.set_command(joints_to_actuators(q0) + 0.05 * np.sin(0.07 * i + np.arange(N_JOINTS)))
        w.step_control()
        for x in (m.q, m.qdot, m.torso_pos, m.torso_rpy, m.com, m.inputs, w._torques, w.actuators.get_state()):
            h.update(np.ascontiguousarray(x, dtype=np.float64).tobytes())
    native = w.native_loop
print(json.dumps({"digest": h.hexdigest(), "native_loop": native, "cpu": numba.config.CPU_NAME,
                  "features": numba.config.CPU_FEATURES}))
"""


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="the generic target checked is x86-64's")
def test_kernels_compiled_for_a_generic_x86_64_give_the_same_bits(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CPU")}
    generic_cache = tmp_path / "numba-generic"
    runs = {
        "host": env,
        "generic": {**env, "NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": str(generic_cache)},
    }
    procs = {name: subprocess.Popen([sys.executable, "-c", SCRIPT], cwd=ROOT, env=e, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True) for name, e in runs.items()}
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, f"{name}: {stderr[-3000:]}"
        out[name] = json.loads(stdout.strip().splitlines()[-1])
    assert out["generic"]["cpu"] == "generic" and out["generic"]["features"] == "", out["generic"]
    assert out["host"]["cpu"] is None, "the host side compiled for this CPU"
    assert any(generic_cache.rglob("*.nbi")), "the generic side compiled its own kernels"
    assert out["host"]["native_loop"] == out["generic"]["native_loop"]
    assert out["generic"]["digest"] == out["host"]["digest"]
