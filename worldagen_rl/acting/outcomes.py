"""Evaluation results as one outcome record per episode, whoever wrote them, and two of them compared.

``worldagen compare A B`` reads each side with :func:`read_outcomes`, which knows
three layouts and turns each episode into an :class:`Outcome`:

* our ``eval.json`` (``worldagen eval``; a file, an ``eval/`` folder or the run
  folder above it): one row per task (``task`` names the env), each with
  ``per_episode`` ``{"seed", "success", ...}``;
* a study cell (``worldagen study``, ``cells/<cell>.json``): ``figures[split]``'s
  ``per_episode`` ``[seed, success]`` pairs, the env from the cell's recipe;
* LeRobot's ``eval_info.json`` (``lerobot-eval``), in either of its layouts:
  ``lerobot/scripts/eval.py`` (lerobot 0.3.3): ``{"per_episode": [{"episode_ix",
  "sum_reward", "max_reward", "success", "seed"}], "aggregated": {...}}``, one env
  the file does not name; ``lerobot/scripts/lerobot_eval.py`` (lerobot 0.4.4,
  ``eval_policy_all``): ``{"per_task": [{"task_group", "task_id", "metrics":
  {"sum_rewards", "max_rewards", "successes", "video_paths"}}], "per_group",
  "overall"}``, which keeps no seeds: episode ``k`` of a task was seeded
  ``--seed`` + ``k`` and, in LIBERO, starts from the task's initial state ``k`` mod 50
  (``lerobot/envs/libero.py``: ``init_state_id`` starts at the sub-env's index and
  steps by ``n_envs``).

:func:`compare_results` then pairs the two sides' episodes on a key (by default
env, task and seed, or env, task and episode index where a side keeps no seeds)
through :func:`~worldagen_rl.acting.metrics.paired_comparison`, the one paired
comparison of the package, per task and pooled.

Examples:
    >>> import tempfile
    >>> folder = Path(tempfile.mkdtemp())
    >>> rows = lambda *ok: [{"task": "robosuite/Lift", "per_episode": [{"seed": s, "success": v}
    ...                                                                 for s, v in enumerate(ok)]}]
    >>> _ = (folder / "a.json").write_text(json.dumps(rows(True, True, False)))
    >>> _ = (folder / "b.json").write_text(json.dumps(rows(False, True, False)))
    >>> c = compare_results(read_outcomes(folder / "a.json"), read_outcomes(folder / "b.json"))
    >>> c.pooled.counts(), c.measurable
    ({'pairs': 3, 'won': 1, 'lost': 0, 'p': 1.0}, False)
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from worldagen_rl.acting.metrics import PairedComparison, markdown_table, paired_comparison
from worldagen_rl.errors import DataFormatError, UnmatchedEpisodesError
from worldagen_rl.io import write_atomic
from worldagen_rl.recipe import flat_keys

#: the fields an episode can be matched on (``--key``)
KEY_FIELDS = ("env", "task", "seed", "episode", "init_state")
#: the significance level below which a difference counts as measured
ALPHA = 0.05
#: initial states per LIBERO task (every suite's ``get_task_init_states``), which LeRobot's episodes cycle through
LIBERO_INIT_STATES = 50
#: the files a folder given to :func:`read_outcomes` may hold, in the order looked for
_IN_FOLDER = ("eval.json", "eval/eval.json", "eval_info.json")
_NEITHER = ("neither our eval.json (a list of task rows with per_episode), a study cell (figures with "
            "per_episode) nor LeRobot's eval_info.json (per_episode or per_task)")


@dataclass(frozen=True)
class Outcome:
    """One episode of an evaluation: where it was played and whether it was solved.

    Args:
        env: the env: our row's ``task`` (an env name, ``robosuite/Lift``), LeRobot's ``task_group``
            (``libero_spatial``), ``""`` where the file names none (LeRobot 0.3's single env).
        task: the task within the env: LeRobot's ``task_id``; ``""`` where the env is the task (ours).
        episode: the episode's index within its (env, task), in seed order where seeds are kept.
        seed: the episode's scene seed (``None``: the file keeps none).
        init_state: the LIBERO initial state it started from (``None``: not known or not LIBERO).
        success: whether it was solved.

    Examples:
        >>> Outcome("libero_10", "3", 7, None, 7, True).label
        'libero_10/3'
    """

    env: str
    task: str
    episode: int
    seed: int | None
    init_state: int | None
    success: bool

    @property
    def label(self) -> str:
        """The task as a table names it: ``env/task``, or the env alone."""
        return "/".join(p for p in (self.env or "(env not named)", self.task) if p)


@dataclass(frozen=True)
class EvaluationResult:
    """The outcomes of one evaluation file, with what it was and what it says of its scenes.

    Args:
        path: the file read.
        layout: which layout it had (``"eval.json"``, ``"study cell"``, ``"lerobot eval_info.json (per_task)"``, ...).
        outcomes: one :class:`Outcome` per episode.
        scene_settings: the settings besides the seed that make its scenes (``env.shift.*``, ``env.horizon``),
            where the file records them; ``None`` where it does not.
    """

    path: Path
    layout: str
    outcomes: tuple[Outcome, ...]
    scene_settings: dict | None = None


def _open(path: Path) -> tuple[Path, object]:
    if path.is_dir():
        found = next((path / name for name in _IN_FOLDER if (path / name).is_file()), None)
        if found is None:
            raise DataFormatError(f"{path}: a folder without an evaluation result (looked for "
                                  f"{', '.join(_IN_FOLDER)})")
        path = found
    elif not path.is_file():
        raise DataFormatError(f"{path}: no such evaluation result")
    try:
        return path, json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataFormatError(f"{path}: not JSON, so {_NEITHER}") from None


def _by_seed(env: str, task: str, episodes: list[tuple[int | None, bool, int | None]]) -> list[Outcome]:
    """Outcomes of (seed, success, init state) triples, indexed in seed order (the order played where none)."""
    order = sorted(range(len(episodes)), key=lambda i: episodes[i][0]) if all(
        s is not None for s, _, _ in episodes) else range(len(episodes))
    return [Outcome(env, task, k, episodes[i][0], episodes[i][2], bool(episodes[i][1])) for k, i in enumerate(order)]


def _scene_settings(flat: dict) -> dict:
    # an empty shift ({}) is no shift, however a writer flattened it
    return {k: v for k, v in flat.items()
            if (k.startswith("env.shift.") or k in ("env.shift", "env.horizon")) and v != {}}


def _ours(path: Path, rows: list, split: str | None) -> EvaluationResult:
    outcomes, settings = [], {}
    for row in rows:
        if split is not None and row.get("split", split) != split:
            raise DataFormatError(f"{path}: holds the {row['split']} scenes, not {split} (--split)")
        episodes = [(e.get("seed"), e["success"], e.get("init_state")) for e in row["per_episode"]]
        outcomes += _by_seed(row["task"], str(row.get("task_id", "")), episodes)
        if isinstance(row.get("measured_with"), dict):
            settings.update(_scene_settings(row["measured_with"]))
    recorded = all(isinstance(r.get("measured_with"), dict) for r in rows)
    return EvaluationResult(path, "eval.json", tuple(outcomes), settings if recorded and rows else None)


def _cell(path: Path, cell: dict, split: str | None) -> EvaluationResult:
    figures = cell["figures"]
    if split is None:
        if len(figures) != 1:
            raise DataFormatError(f"{path}: a study cell with the {' and '.join(figures)} scenes: pick one "
                                  "with --split")
        split = next(iter(figures))
    if split not in figures:
        raise DataFormatError(f"{path}: a study cell without {split} scenes (it holds {', '.join(figures)})")
    env = cell.get("recipe", {}).get("env", {})
    tasks = list(env.get("tasks") or [env.get("name", "")])
    first = figures[split].get("first_seed", 0)
    grouped: dict[str, list] = {}
    for seed, ok in figures[split]["per_episode"]:  # a task's seeds are first + 1000 * its index + k (eval_task)
        grouped.setdefault(tasks[min(max((seed - first) // 1000, 0), len(tasks) - 1)], []).append((seed, ok, None))
    outcomes = [o for name, episodes in grouped.items() for o in _by_seed(name, "", episodes)]
    settings = _scene_settings(flat_keys(env, "env.")) if env else None
    return EvaluationResult(path, f"study cell ({split})", tuple(outcomes), settings)


def _lerobot_episodes(path: Path, info: dict) -> EvaluationResult:
    episodes = sorted(info["per_episode"], key=lambda e: e["episode_ix"])
    outcomes = tuple(Outcome("", "", int(e["episode_ix"]), e.get("seed"), None, bool(e["success"])) for e in episodes)
    return EvaluationResult(path, "lerobot eval_info.json (per_episode)", outcomes)


def _lerobot_tasks(path: Path, info: dict) -> EvaluationResult:
    outcomes = []
    for entry in info["per_task"]:
        group, successes = str(entry["task_group"]), entry["metrics"]["successes"]
        libero = group.startswith("libero")
        outcomes += [Outcome(group, str(entry["task_id"]), k, None, k % LIBERO_INIT_STATES if libero else None,
                             bool(ok)) for k, ok in enumerate(successes)]
    return EvaluationResult(path, "lerobot eval_info.json (per_task)", tuple(outcomes))


def read_outcomes(path: str | Path, split: str | None = None) -> EvaluationResult:
    """The episodes of an evaluation result: our ``eval.json``, a study cell or LeRobot's ``eval_info.json``.

    Args:
        path: the file, or a folder holding ``eval.json``, ``eval/eval.json`` (a run folder) or ``eval_info.json``.
        split: the scenes to read from a study cell, which keeps ``validation`` and ``test``; for an
            ``eval.json``, the split its rows must name. Defaults to ``None`` (a cell's only split).

    Raises:
        DataFormatError: no such file, not JSON, or none of the three layouts (one line, exit 2).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "eval_info.json"
        >>> _ = path.write_text(json.dumps({"per_task": [{"task_group": "libero_10", "task_id": 0,
        ...     "metrics": {"sum_rewards": [1.0, 0.0], "max_rewards": [1.0, 0.0], "successes": [True, False]}}]}))
        >>> result = read_outcomes(path)
        >>> result.layout, [(o.label, o.episode, o.init_state, o.success) for o in result.outcomes]
        ('lerobot eval_info.json (per_task)', [('libero_10/0', 0, 0, True), ('libero_10/0', 1, 1, False)])
    """
    path, data = _open(Path(path))
    try:
        if isinstance(data, list) and all(isinstance(r, dict) and "task" in r and "per_episode" in r for r in data):
            return _ours(path, data, split)
        if isinstance(data, dict) and isinstance(data.get("figures"), dict) and "cell" in data:
            return _cell(path, data, split)
        if isinstance(data, dict) and isinstance(data.get("per_task"), list):
            return _lerobot_tasks(path, data)
        if isinstance(data, dict) and isinstance(data.get("per_episode"), list):
            return _lerobot_episodes(path, data)
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, DataFormatError):
            raise
        raise DataFormatError(f"{path}: an evaluation result with a field missing or of another type "
                              f"({type(err).__name__}: {err})") from None
    raise DataFormatError(f"{path}: {_NEITHER}")


@dataclass(frozen=True)
class ResultComparison:
    """Two evaluation results compared episode by episode: per task (``tasks``, by A's tasks) and pooled.

    ``won`` counts the episodes A solved and B did not; ``measurable`` is whether the pooled exact McNemar
    ``p`` is below :data:`ALPHA`.
    """

    a: EvaluationResult
    b: EvaluationResult
    key: tuple[str, ...]
    tasks: tuple[tuple[str, PairedComparison], ...]
    pooled: PairedComparison

    @property
    def measurable(self) -> bool:
        return self.pooled.pairs > 0 and self.pooled.p < ALPHA

    def verdict(self) -> str:
        """One sentence: which side is ahead, or that the difference is not measurable."""
        c = self.pooled
        if c.pairs == 0:
            return "no episodes to compare"
        said = f"{c.pairs} paired episodes, A won {c.won} and lost {c.lost}, exact McNemar p = {c.p:.3g}"
        if not self.measurable:
            return f"no measurable difference: {said} >= {ALPHA} (neither is shown better on these scenes)"
        return f"{'A' if c.won > c.lost else 'B'} is better on these scenes: {said} < {ALPHA}"

    def table(self) -> str:
        """The markdown table: each task, then the pooled row (only where there are several tasks)."""
        rows = [*self.tasks, *((("all (pooled)", self.pooled),) if len(self.tasks) > 1 else ())]
        return markdown_table([
            {"task": name, "A success [95% CI]": str(c.a), "B success [95% CI]": str(c.b), "pairs": c.pairs,
             "won / lost / ties": f"{c.won} / {c.lost} / {c.ties}", "exact McNemar p": f"{c.p:.3g}",
             "difference": "not measurable" if c.p >= ALPHA else ("A better" if c.won > c.lost else "B better")}
            for name, c in rows])

    def report(self) -> str:
        """What ``worldagen compare`` prints: the sides, the key, the table and the verdict."""
        lines = [f"A: {self.a.path} ({self.a.layout}, {len(self.a.outcomes)} episodes)",
                 f"B: {self.b.path} ({self.b.layout}, {len(self.b.outcomes)} episodes)",
                 f"matched on: {', '.join(self.key)}"]
        if "episode" in self.key:
            lines.append("  (by episode index: this pairs the same scenes only where both ran with the same first "
                         "seed, as a LeRobot per_task file keeps none)")
        lines += ["", self.table(), "", self.verdict()]
        if len(self.tasks) > 1:
            lines.append(f"(each task's p is its own test, at {ALPHA} each, uncorrected for {len(self.tasks)} tasks)")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        """The JSON ``--json`` writes: the sides, the key, each task's and the pooled figures, the verdict."""
        def figures(c: PairedComparison) -> dict:
            return {"pairs": c.pairs, "won": c.won, "lost": c.lost, "ties": c.ties, "p": c.p,
                    "a": c.a.as_dict(), "b": c.b.as_dict(), "measurable": c.pairs > 0 and c.p < ALPHA}

        return {"a": {"path": str(self.a.path), "layout": self.a.layout, "episodes": len(self.a.outcomes)},
                "b": {"path": str(self.b.path), "layout": self.b.layout, "episodes": len(self.b.outcomes)},
                "key": list(self.key), "alpha": ALPHA,
                "tasks": [{"task": name, **figures(c)} for name, c in self.tasks],
                "pooled": figures(self.pooled), "verdict": self.verdict()}

    def write(self, path: str | Path) -> None:
        """Write :meth:`as_dict` to ``path`` as JSON, atomically (a killed run leaves no torn file)."""
        write_atomic(path, json.dumps(self.as_dict(), indent=2) + "\n")


def _default_key(a: EvaluationResult, b: EvaluationResult) -> tuple[str, ...]:
    seeded = all(o.seed is not None for side in (a, b) for o in side.outcomes)
    tasks = any(o.task for side in (a, b) for o in side.outcomes)  # where the env is the task, env names it
    return ("env", *(("task",) if tasks else ()), "seed" if seeded else "episode")


def compare_results(a: EvaluationResult, b: EvaluationResult, key: Sequence[str] | None = None) -> ResultComparison:
    """Compare evaluation ``a`` with ``b`` on the same scenes, per task of ``a`` and pooled.

    Args:
        a, b: two :func:`read_outcomes` results.
        key: the :data:`KEY_FIELDS` an episode is matched on. Defaults to ``("env", "task", "seed")``, or
            ``"episode"`` in place of ``"seed"`` where a side keeps no seeds (LeRobot's ``per_task``); without
            ``"task"`` where neither side names tasks within its envs (ours).

    Raises:
        DataFormatError: a key field that is not one, or that a side does not record.
        UnmatchedEpisodesError: the sides played other scenes: an episode of one without its match in the
            other (named, through :func:`~worldagen_rl.acting.metrics.paired_comparison`), or scene settings
            (``env.shift``, ``env.horizon``) that differ where both record them.
    """
    key = tuple(key) if key else _default_key(a, b)
    unknown = [f for f in key if f not in KEY_FIELDS]
    if unknown:
        raise DataFormatError(f"--key: {', '.join(unknown)}: expected fields among {', '.join(KEY_FIELDS)}")
    for side, result in (("A", a), ("B", b)):
        missing = [f for f in key if f in ("seed", "init_state")
                   and any(getattr(o, f) is None for o in result.outcomes)]
        if missing:
            raise DataFormatError(f"{result.path}: ({side}, {result.layout}) records no {missing[0]} for some "
                                  "episodes: match on another key (--key env,task,episode pairs by index)")
    if a.scene_settings is not None and b.scene_settings is not None and a.scene_settings != b.scene_settings:
        differ = sorted(k for k in a.scene_settings.keys() | b.scene_settings.keys()
                        if a.scene_settings.get(k) != b.scene_settings.get(k))
        raise UnmatchedEpisodesError(
            f"paired comparison: the arms played other scenes: {differ[0]} is {a.scene_settings.get(differ[0])!r} "
            f"in A and {b.scene_settings.get(differ[0])!r} in B" + (f" ({len(differ) - 1} more)" if differ[1:] else ""))
    rows_a, rows_b = ([asdict(o) for o in r.outcomes] for r in (a, b))
    pooled = paired_comparison(rows_a, rows_b, key=key)
    of = lambda row: tuple(row[f] for f in key)  # noqa: E731
    labels = {}
    for o, row in zip(a.outcomes, rows_a):
        labels.setdefault(o.label, []).append(row)
    tasks = []
    for label, group in labels.items():
        keys = {of(r) for r in group}
        tasks.append((label, paired_comparison(group, [r for r in rows_b if of(r) in keys], key=key)))
    return ResultComparison(a, b, key, tuple(tasks), pooled)


__all__ = ["ALPHA", "KEY_FIELDS", "EvaluationResult", "Outcome", "ResultComparison", "compare_results",
           "read_outcomes"]
