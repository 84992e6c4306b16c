"""The ladder of deme tests (paper 2.7): one table, every deme the same task with other lengths.

Deme k runs the first first_control_s + k * control_step_s of the walk under neural control, then
inhibited_s with neural control inhibited, and stops. Once the neural part covers the whole walk,
control passes back to the balancer instead, and each further deme extends the balancing by
balance_step_s. With the paper's numbers (0.4, 0.2, 0.6, a 3.4 s walk, 3 extensions) that is 19 demes.

"Inhibited" means: the evolved networks' outputs are replaced by zero while the suggested joint
trajectories go on, so the robot's fate in that tail shows how well the networks left it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    # Annotations only: RunConfig checks at validation that evolution.n_demes matches this ladder,
    # so common.config imports this module, which therefore imports nothing of it at run time.
    from demewalk.common.config import RunConfig, TrialConfig

_EPS = 1e-9


@dataclass(frozen=True, slots=True)
class DemeTest:
    """One deme's test. Times (s) are relative to the start of the walk."""

    deme: int
    control_end_s: float  # evolved networks are inhibited from here on (if before end_s)
    end_s: float  # the test stops here
    after: Literal["inhibited", "balance"]

    @property
    def length_s(self) -> float:
        return self.end_s


def deme_tests(trial: TrialConfig, walk_duration_s: float) -> tuple[DemeTest, ...]:
    """The ladder for a walk of walk_duration_s (s) under the trial config's ladder fields."""
    n_partial = (walk_duration_s - trial.first_control_s) / trial.control_step_s
    if n_partial < -_EPS or abs(n_partial - round(n_partial)) > 1e-6:
        raise ValueError(
            f"walk of {walk_duration_s} s is not first_control_s={trial.first_control_s} plus a whole "
            f"number of control_step_s={trial.control_step_s}"
        )
    tests: list[DemeTest] = []
    for k in range(round(n_partial)):
        control = trial.first_control_s + k * trial.control_step_s
        tests.append(DemeTest(k, round(control, 9), round(control + trial.inhibited_s, 9), "inhibited"))
    for j in range(trial.balance_extensions + 1):
        end = round(walk_duration_s + (j + 1) * trial.balance_step_s, 9)
        tests.append(DemeTest(len(tests), end, end, "balance"))
    return tuple(tests)


def ladder(cfg: RunConfig) -> tuple[DemeTest, ...]:
    """The run's ladder of deme tests, derived from its walk (the schedule's walk_duration_s)."""
    return deme_tests(cfg.trial, cfg.trajectory.duration_s)
