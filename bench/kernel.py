"""Time the pneumatic kernel: one physics step of all 12 actuators, sub-steps included.

    .venv/bin/python bench/kernel.py [--dt 0.002] [--steps 20000]

Prints the median microseconds per physics step of the compiled kernel (timed in batches run from
compiled code, after the JIT warm-up) and of ActuatorBank.step called from Python (dispatch
included), at 500 Hz and 1 kHz unless --dt is given, then one JSON line whose kernel_us_per_step is
the figure at the first step size.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from demewalk.common.config import PneumaticConfig
from demewalk.worker.actuators import ActuatorBank, measure_bank_step_us, measure_kernel_us_per_step


def main(dts: list[float], n_steps: int) -> dict[str, float]:
    """Measure and print µs per physics step for each step size; returns the figures by name."""
    cfg = PneumaticConfig()
    results: dict[str, float] = {}
    for dt in dts:
        n_sub = ActuatorBank(cfg, dt).n_substeps
        kernel = measure_kernel_us_per_step(cfg, dt, n_steps)
        bank = measure_bank_step_us(cfg, dt, n_steps)
        print(f"dt {dt * 1e3:g} ms, {n_sub} sub-steps: kernel {kernel:5.2f} µs/step, "
              f"ActuatorBank.step {bank:5.2f} µs/call")
        results[f"kernel_us_per_step_dt{dt * 1e3:g}ms"] = kernel
        results[f"bank_step_us_dt{dt * 1e3:g}ms"] = bank
    results["kernel_us_per_step"] = results[f"kernel_us_per_step_dt{dts[0] * 1e3:g}ms"]
    print(json.dumps(results))
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dt", type=float, action="append", help="physics step (s); repeatable")
    parser.add_argument("--steps", type=int, default=20000, help="physics steps timed per figure")
    args = parser.parse_args()
    main(args.dt or [0.002, 0.001], args.steps)
