"""Choosing a method's step size (and repulsion form) on validation seeds, before any test seed runs.

:func:`tuning_grid` varies only what :class:`TuneConfig` names and keeps every other option of the method's
setting (its margins, lanes, arm term, filter, sampler limits) as it is: the grid is built by replacing fields of
the setting itself, never by re-listing them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

from radp_bench.methods import MethodConfig
from radp_guide._checks import check_fields

__all__ = ["TuneConfig", "tuning_grid", "best"]


@dataclass(frozen=True)
class TuneConfig:
    """Tuning on validation seeds ``0 .. val_episodes - 1`` (disjoint from the test seeds).

    Attributes:
        etas: the Polyak step sizes tried (>= 0 each).
        forms: the repulsion forms tried (Cartesian guides).
        obstacles: obstacle kinds a setting is scored on (summed).
        metric: what is maximised: tcp-only success or strict_success (tcp and whole arm clear).
        val_episodes: validation seeds per obstacle kind.
    """

    etas: tuple[float, ...] = (0.25, 0.5, 1.0)
    forms: tuple[Literal["metric", "sigmoid"], ...] = ("metric",)
    obstacles: tuple[str, ...] = ("static", "dynamic")
    metric: Literal["success", "strict_success"] = "strict_success"
    val_episodes: int = 20

    def __post_init__(self) -> None:
        check_fields(self)
        object.__setattr__(self, "etas", tuple(self.etas))
        object.__setattr__(self, "forms", tuple(self.forms))
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        if not self.etas or any(isinstance(e, bool) or not isinstance(e, int | float) or not math.isfinite(e) or e < 0
                                for e in self.etas):
            raise ValueError(f"TuneConfig.etas must be one or more finite step sizes >= 0, got {self.etas}")
        if not self.forms or any(f not in ("metric", "sigmoid") for f in self.forms):
            raise ValueError(f"TuneConfig.forms must be one or more of 'metric', 'sigmoid', got {self.forms}")
        if not self.obstacles:
            raise ValueError("TuneConfig.obstacles must name at least one obstacle kind")
        if self.metric not in ("success", "strict_success"):
            raise ValueError(f"TuneConfig.metric must be success or strict_success, got {self.metric!r}")
        if isinstance(self.val_episodes, bool) or not isinstance(self.val_episodes, int) or self.val_episodes < 1:
            raise ValueError(f"TuneConfig.val_episodes must be an int >= 1, got {self.val_episodes!r}")


def tuning_grid(setting: MethodConfig, tune: TuneConfig) -> list[tuple[dict, MethodConfig]]:
    """``(label, setting)`` for every form x eta of ``tune``: ``setting`` with only its step size and its
    repulsion's form replaced (a joint-space guide has no form: only the etas vary)."""
    out = []
    forms = tune.forms if setting.guide.avoid is not None else (None,)
    for form in forms:
        guide = setting.guide
        if form is not None:
            avoid = guide.avoid
            guide = replace(guide, avoid=replace(avoid, repel=replace(avoid.repel, form=form)))
        for eta in tune.etas:
            sampler = replace(setting.sampler, step=replace(setting.sampler.step, eta=eta))
            label = {"eta": eta} if form is None else {"form": form, "eta": eta}
            out.append((label, replace(setting, guide=guide, sampler=sampler)))
    return out


def best(scores: list[list[float]], etas: list[float]) -> int:
    """The index of the best summed score; ties go to the smaller eta, then to the earlier setting (sums rounded:
    equal success counts must tie, whatever the float sum of their rates)."""
    return max(range(len(scores)), key=lambda i: (round(sum(scores[i]), 9), -etas[i], -i))
