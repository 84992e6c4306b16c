"""Shared cases of the control-tick tests: configs with and without sensor noise, genomes of every size.

The pinned results were recorded with the Python control tick of the code before the compiled tick
existed (main at dcc231c); tests/test_tick_pins.py holds both paths to them. Their last bits depend on
the numeric platform: numpy dispatches its loops to the widest SIMD level the CPU has, and OpenBLAS
its kernels to the CPU's core type, and each rounds its own way (an AMD EPYC with AVX2, numpy at
X86_V3 and OpenBLAS's Haswell kernels, differs in the last bits from the machine the first pins were
made on). So there is one pin file per platform (PLATFORM_KEY), each written by that commit's code on
such a machine: `python tests/tick_cases.py` in a checkout of dcc231c writes tests/data/tick_pins.json,
which is then copied to pin_file(). tests/data/tick_pins.json itself holds the pins of the project's
first machine, whose platform was not recorded then.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt

from demewalk.common.config import RunConfig, apply_overrides
from demewalk.common.genome import GenomeLayout
from demewalk.common.messages import TrialResult

#: The pins predate the soles' torsional friction and the pushes' cap at 13.5 N s, so they hold the
#: config of their time (no friction, pushes up to 15 N s).
CFG = apply_overrides(RunConfig(), ["world.foot_spinning_friction_m=0", "trial.push_impulse_max_n_s=15.0"])
#: Sensor noise on every channel, of the size a real IMU and encoders have.
NOISY = apply_overrides(CFG, ["world.imu_accel_noise_m_s2=0.05", "world.imu_gyro_noise_rad_s=0.01",
                              "world.joint_angle_noise_rad=0.002"])
CONFIGS = {"quiet": CFG, "noisy": NOISY}
#: Random genomes' weight sizes (standard deviation of a normal draw); 0.0 is the zero genome.
SCALES = (0.0, 0.01, 0.1, 1.0, 10.0)
def platform_key() -> str:
    """The numeric platform: the machine, numpy's widest SIMD level found, OpenBLAS's core type."""
    import ctypes
    import glob
    import platform

    simd = _numpy_simd()
    core = "unknown"
    for lib in glob.glob(str(Path(np.__file__).parent) + ".libs/libscipy_openblas*.so"):
        try:
            fn = ctypes.CDLL(lib).scipy_openblas_get_corename64_
        except (OSError, AttributeError):
            continue
        fn.restype = ctypes.c_char_p
        core = fn().decode()
    return f"{platform.machine()}-numpy_{simd}-openblas_{core}"


def _numpy_simd() -> str:
    from numpy._core._multiarray_umath import __cpu_baseline__, __cpu_dispatch__, __cpu_features__

    levels = [f for f in __cpu_dispatch__ if f.startswith("X86_V") and __cpu_features__.get(f)]
    return max([*levels, *[b for b in __cpu_baseline__ if b.startswith("X86_V")]] or ["none"])


PLATFORM_KEY = platform_key()
DATA = Path(__file__).resolve().parent / "data"


def pin_file(key: str = PLATFORM_KEY) -> Path:
    """This platform's pins, or the first machine's where this platform has none."""
    own = DATA / f"tick_pins-{key}.json"
    return own if own.is_file() else DATA / "tick_pins.json"


PIN_FILE = pin_file()
#: (config, genome scale, deme, trial seed) of the pinned trials.
PIN_CASES = tuple((c, s, d, seed) for c in CONFIGS for s, d in ((0.0, 18), (0.1, 6), (1.0, 12), (10.0, 3))
                  for seed in (101, 202))


def genome(layout: GenomeLayout, scale: float, seed: int = 5) -> npt.NDArray[np.float32]:
    """A genome of normal weights of this standard deviation (all zero for 0.0)."""
    if scale == 0.0:
        return layout.zeros()
    return (np.random.default_rng(seed).normal(0.0, scale, layout.n_weights)).astype(np.float32)


def as_record(tr: TrialResult) -> dict[str, object]:
    """A trial result with every float as its exact hex form, for comparing bit for bit."""
    return {"time_survived_s": tr.time_survived_s.hex(), "fell": tr.fell, "diverged": tr.diverged,
            "condition": tr.condition, "total": tr.total.hex(),
            "terms": {k: float(v).hex() for k, v in sorted(tr.terms.items())}}


def _write_pins() -> None:
    from demewalk.worker.trial import TrialRunner

    out = []
    for name, cfg in CONFIGS.items():
        with TrialRunner(cfg) as runner:
            for c, scale, deme, seed in PIN_CASES:
                if c != name:
                    continue
                tr = runner.run_trial(genome(runner.layout, scale), runner.tests[deme], seed)
                out.append({"config": c, "scale": scale, "deme": deme, "seed": seed, "result": as_record(tr)})
    PIN_FILE.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    sys.exit(_write_pins())
