"""Figures reported by evaluation, TTT and studies: success rates with intervals, paired tests, chain lengths.

Two arms (a policy before and after TTT, a study's two arms, exact and
approximate acting) are compared in one way, :func:`paired_comparison`: on the
same episodes, each one matched by a key (task, seed, ...), with the exact
McNemar test on the episodes only one arm solved. Its input is the
per-episode rows an evaluation already writes (``eval.json``'s
``per_episode``, flattened with :func:`episode_rows`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import asdict, dataclass

from worldagen_rl.errors import UnmatchedEpisodesError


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


def episode_rows(records: Iterable[dict], label: str = "task") -> list[dict]:
    """The per-episode rows of summary records (``eval.json``'s task rows), each with its record's ``label``.

    Examples:
        >>> episode_rows([{"task": "toy/Reach", "per_episode": [{"seed": 7, "success": True}]}])
        [{'task': 'toy/Reach', 'seed': 7, 'success': True}]
    """
    return [{label: record.get(label), **episode} for record in records for episode in record.get("per_episode", [])]


@dataclass(frozen=True)
class PairedComparison:
    """Two arms on the same episodes: those only the first solved (``won``), only the second (``lost``), both or
    neither (``ties``), each arm's success rate and the two-sided exact McNemar ``p`` (unrounded: tables round it).

    Examples:
        >>> c = paired_comparison([{"seed": 1, "success": True}], [{"seed": 1, "success": False}], key="seed")
        >>> c.won, c.lost, c.ties, c.p, str(c.a)
        (1, 0, 0, 1.0, '100.0% [20.7, 100.0] (1/1)')
    """

    pairs: int
    won: int
    lost: int
    ties: int
    a: SuccessRate
    b: SuccessRate
    p: float

    def counts(self) -> dict:
        """``{"pairs", "won", "lost", "p"}``: the test as the TTT and study reports record it."""
        return {"pairs": self.pairs, "won": self.won, "lost": self.lost, "p": self.p}


def _key_of(key: str | Sequence[str] | Callable[[dict], Hashable]) -> tuple[Callable[[dict], Hashable], Callable]:
    """The match key of a row and how a key is named in a message."""
    if callable(key):
        return key, repr
    fields = (key,) if isinstance(key, str) else tuple(key)
    return (lambda row: tuple(row.get(f) for f in fields),
            lambda k: " ".join(f"{f}={v}" for f, v in zip(fields, k)))


def paired_comparison(a: Iterable[dict], b: Iterable[dict], key: str | Sequence[str] | Callable[[dict], Hashable]
                      = ("task", "seed"), success: str = "success") -> PairedComparison:
    """Compare arm ``a`` with arm ``b`` episode by episode, on per-episode rows matched by ``key``.

    Args:
        a, b: per-episode rows (dicts), such as :func:`episode_rows` of two ``eval.json`` files.
        key: the fields that name an episode (``("task", "seed")``: an evaluation's), or a function of a row.
            Defaults to ``("task", "seed")``.
        success: the field holding whether the episode was solved. Defaults to ``"success"``.

    Returns:
        the :class:`PairedComparison`; ``won`` counts the episodes ``a`` solved and ``b`` did not. Without
        episodes, ``pairs`` is 0 and ``p`` is 1.

    Raises:
        UnmatchedEpisodesError: an episode of one arm without its match in the other, or an episode twice in
            an arm; the message names them (the first few).

    Examples:
        >>> before = [{"task": "Lift", "seed": s, "success": ok} for s, ok in [(0, True), (1, False), (2, False)]]
        >>> after = [{"task": "Lift", "seed": s, "success": ok} for s, ok in [(2, True), (1, True), (0, True)]]
        >>> paired_comparison(after, before).counts()
        {'pairs': 3, 'won': 2, 'lost': 0, 'p': 0.5}
        >>> paired_comparison(after, before[:2])
        Traceback (most recent call last):
        ...
        worldagen_rl.errors.UnmatchedEpisodesError: paired comparison: the arms played other episodes: 1 of the first has no match in the second (task=Lift seed=2)
    """
    of, name = _key_of(key)
    arms = []
    for rows in (a, b):
        outcome: dict = {}
        twice = []
        for row in rows:
            k = of(row)
            if k in outcome:
                twice.append(k)
            outcome[k] = bool(row[success])
        if twice:
            which = "first" if not arms else "second"
            raise UnmatchedEpisodesError(f"paired comparison: the {which} arm holds {len(twice)} episode(s) twice "
                                         f"({_names(twice, name)})")
        arms.append(outcome)
    first, second = arms
    only_a = [k for k in first if k not in second]
    only_b = [k for k in second if k not in first]
    if only_a or only_b:
        said = [f"{len(ks)} of the {this} {'has' if len(ks) == 1 else 'have'} no match in the {other} ({_names(ks, name)})"
                for ks, this, other in ((only_a, "first", "second"), (only_b, "second", "first")) if ks]
        raise UnmatchedEpisodesError("paired comparison: the arms played other episodes: " + "; ".join(said))
    won = sum(ok and not second[k] for k, ok in first.items())
    lost = sum(second[k] and not ok for k, ok in first.items())
    return PairedComparison(pairs=len(first), won=won, lost=lost, ties=len(first) - won - lost,
                            a=SuccessRate.of(first.values()), b=SuccessRate.of(second[k] for k in first),
                            p=mcnemar_exact(won, lost))


def _names(keys: list, name: Callable, most: int = 5) -> str:
    shown = ", ".join(name(k) for k in keys[:most])
    return shown + (f", ... ({len(keys) - most} more)" if len(keys) > most else "")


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


__all__ = [
    "PairedComparison", "SuccessRate", "UnmatchedEpisodesError", "average_chain_length", "episode_rows",
    "markdown_table", "mcnemar_exact", "paired_comparison", "wilson_interval",
]
