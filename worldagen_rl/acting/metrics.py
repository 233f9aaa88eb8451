"""Figures reported by evaluation, TTT and studies: success rates with intervals, paired tests, chain lengths."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score 95% interval of a success rate.

    Honest at small counts and at 0% or 100%, where the normal approximation
    collapses to a point.

    Examples:
        >>> lo, hi = wilson_interval(50, 50)
        >>> round(lo, 3), hi
        (0.929, 1.0)
        >>> wilson_interval(0, 0)
        (0.0, 1.0)
    """
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, round(centre + half, 12))


@dataclass
class SuccessRate:
    """A success rate over episodes, with its 95% (Wilson) interval.

    Examples:
        >>> SuccessRate.of([True, True, False, True])
        SuccessRate(successes=3, episodes=4, rate=0.75, low=0.301, high=0.954)
    """

    successes: int
    episodes: int
    rate: float
    low: float
    high: float

    @classmethod
    def of(cls, outcomes) -> "SuccessRate":
        outcomes = [bool(o) for o in outcomes]
        k, n = sum(outcomes), len(outcomes)
        lo, hi = wilson_interval(k, n)
        return cls(k, n, round(k / n, 4) if n else 0.0, round(lo, 3), round(hi, 3))

    def __str__(self) -> str:
        return f"{100 * self.rate:.1f}% [{100 * self.low:.1f}, {100 * self.high:.1f}] ({self.successes}/{self.episodes})"

    def as_dict(self) -> dict:
        return asdict(self)


def mcnemar_exact(won: int, lost: int) -> float:
    """Two-sided exact McNemar p-value of paired outcomes: ``won`` pairs only the first arm solved, ``lost`` only the second.

    The discordant pairs are a binomial(won + lost, 1/2) under no difference;
    concordant pairs carry no information and are not counted.

    Examples:
        >>> round(mcnemar_exact(12, 2), 4), mcnemar_exact(0, 0)
        (0.0129, 1.0)
    """
    n, k = won + lost, min(won, lost)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, 2 * tail)


def average_chain_length(subtasks_done) -> float:
    """CALVIN's average sequence length: mean number of sub-tasks done in a row.

    Examples:
        >>> average_chain_length([4, 2, 0, 3])
        2.25
    """
    values = [int(v) for v in subtasks_done]
    return sum(values) / len(values) if values else 0.0


def markdown_table(rows: list[dict], columns: list[str] | None = None) -> str:
    """A GitHub markdown table of ``rows`` (dicts), columns in the given order.

    Examples:
        >>> print(markdown_table([{"task": "Lift", "success": "90%"}]))
        | task | success |
        | --- | --- |
        | Lift | 90% |
    """
    columns = columns or list(rows[0]) if rows else []
    lines = ["| " + " | ".join(columns) + " |", "| " + " | ".join("---" for _ in columns) + " |"]
    for row in rows:
        lines.append("| " + " | ".join(str(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)
