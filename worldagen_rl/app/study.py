"""Studies: a grid of cells (regime x arm x training seed) that survives machines starting empty.

``worldagen study recipes/studies/<name>.yaml`` runs every cell of the grid that
has no result yet. A cell collects (or reuses) its regime's seeded
demonstrations, pretrains one training seed of one arm, and evaluates it on
the validation scenes and on the test scenes (``eval.split``, a disjoint
range: settings are chosen on validation scenes, figures are reported on test
scenes). Each finished cell writes one small JSON file under
``<results>/cells/`` (the resolved recipe, its hash, the code's commit, the
figures and every episode's seed and outcome) and, with ``--commit``, commits
it at once: only the repository survives from one day to the next, so a
study may span several sessions. Checkpoints and stores stay under
``<runs>/`` (out of git; a cell's run folder is named by the cell and the hash
of what it computes, so a changed recipe never resumes an older run); the
cell file says what regenerates them.

Running the study again skips finished cells and resumes the one it was in
(collection and pretraining resume; an evaluation split already written is
reused); a cell whose file holds another recipe's run is run again, the old file moved to
``cells/superseded/``, never overwritten. Several runners may share one study (``--jobs 2``, or two commands):
each takes a cell by locking it, so no cell runs twice at once. ``--backend ray`` sends the cells to a Ray
cluster instead, each a task on a worker, the driver alone writing and committing the cell files
(:func:`run_study_on_ray`, docs/ray.md).

``worldagen study ... --report`` rebuilds the report from the cell files
alone: success with Wilson 95% intervals per cell and pooled per arm and
regime, exact McNemar tests pairing the two compared arms on the same
(training seed, scene), and a plot of test success against the regime per
arm. A cell file whose recipe or code differs from the study's is flagged
and left out of every pooled figure, never silently mixed in. With no
finished cell it refuses, leaving the tables there as they are.

A cell's identity is what it reads of its recipe (:data:`CELL_READS`, less
where and how fast it runs): a changed default of a setting no cell uses
(``ttt.*``, ``logger.*``) leaves every finished cell finished. Each cell file
carries a digest of its own figures (``figures_sha256``), checked on every
read: a file whose figures were edited is flagged, never run over nor
pooled. ``--seal`` adds the digest to the files written before cells had
one; ``--cells`` lists every cell (done, pending, flagged, dropped) and
``--check`` exits 1 where any is pending or flagged (CI runs it on every
committed study). Regime and arm names are letters, digits and ``_``, so the
``-`` that joins them into a cell's name, file and folder occurs nowhere
else. With ``logger`` keys (those of a recipe: ``backend``, ``project``) the
study logs each finished cell's figures through TorchRL's logger, in
``<runs>/logs/study``.

A chained study (``train_chunk`` or ``eval_shard_episodes`` set) is one a whole cell would not fit in a
sitting of one core (LIBERO: issue 35 asks for cells of at most about an hour). Each training run of the grid
becomes a chain of cells, each its own small file under ``cells/`` and, with ``--commit``, its own commit:

- ``<regime>-collect-t<k>``: task ``k``'s demonstrations into the store the regime's arms and seeds share
  (task ``k`` keeps the seeds a whole collection gives it);
- ``<regime>-<arm>-s<seed>-train<end>``: the run trained from its last checkpoint to step ``end``, every
  ``train_chunk`` steps and ``train.steps`` (a multiple of ``train.checkpoint_every``): the run's own schedule
  cut at checkpoints, so the training stream is the uncut run's, bit for bit (the RNGs, optimiser and
  scheduler resume from the checkpoint; tested);
- ``<regime>-<arm>-s<seed>-<split>`` or ``...-<split>-<first>-<last>``: episodes ``[first, last)`` of each task
  of the final weights on a split, ``eval_shard_episodes`` a cell, each the episode the uncut evaluation
  plays with that seed (the same env build, scene and, on LIBERO's test split, official initial state).

A cell file holds its figures, ``seconds``, ``peak_memory_mb``, the load average before and after, the host,
the command, the code's commit, what it read of its recipe (``recipe``) and that part's digest
(``recipe_sha256``), and the digest of the weights it trained or measured (``weights_sha256``); an evaluation
whose weights are not those its run's last train cell recorded is flagged. A cell runs once the cells before it
(:meth:`Study.depends`) are done; with ``--jobs 2`` a runner waits while another holds the cell it needs next.
``--cells`` lists the chain, each pending cell with what it waits for. ``--report`` pools each run's
evaluation cells, split by split once every shard of it is done, into the figures one cell would have: the
same rates, Wilson intervals and exact McNemar pairs on (training seed, scene); a LIBERO test scene is one
official initial state. A machine that starts empty makes again what a cell reads before it runs (the store
from its seeds; the run from the last checkpoint it has, else from step 0), which that cell's ``seconds``
then include: keep ``<runs>/`` between machines where that costs more than a cell. A chained study runs on
the local backend only; it logs no figures (``logger``).

A study file:

.. code-block:: yaml

    study: wm_lift                 # results under docs/results/wm_lift/
    recipe: ../lift/quickstart.yaml  # the base recipe of every cell (relative to this file)
    overrides: [train.steps=600]   # over the base, for every cell
    regimes:                       # in the order of the plot's axis
      demos_10: [data.episodes=10]
      demos_25: [data.episodes=25]
    arms:
      wm: [model.world_model=true]
      nowm: [model.world_model=false]
    seeds: [0, 1, 2]               # training seeds
    validation_episodes: 30
    test_episodes: 50
    dropped:                       # cells not to run, and why (optional)
      demos_25-nowm-s2: the machine was needed elsewhere
    logger: {backend: csv}         # log each finished cell's figures (optional)
    train_chunk: 1000              # chained (optional): training steps per train cell
    eval_shard_episodes: 10        # chained (optional): episodes per task one evaluation cell plays

Examples:
    >>> from worldagen_rl.acting.metrics import mcnemar_exact
    >>> round(mcnemar_exact(3, 5), 3)  # 3 scenes won, 5 lost: no measurable difference
    0.727
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import platform
import re
import shlex
import socket
import subprocess
import sys
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

import torch
from omegaconf import OmegaConf
from tqdm.auto import tqdm
from omegaconf.errors import OmegaConfBaseException

from worldagen_rl.io import json_digest, sha256_file, write_atomic
from worldagen_rl.models.config import PRESET_VALUES, WorldAgenConfig
from worldagen_rl.recipe import (Recipe, RecipeError, changed_keys, check_env, eval_seed, flat_keys, load_recipe,
                                 recipe_dict, store_paths, task_names, with_values)
from worldagen_rl.acting.ray_backend import connect, ray, worker_info
from worldagen_rl.acting.run_folder import latest_checkpoint
from worldagen_rl.acting.evaluate import run_eval
from worldagen_rl.acting.loggers import make_logger
from worldagen_rl.app.jobs import peak_memory_mb, run_collect
from worldagen_rl.acting.metrics import SuccessRate, markdown_table, paired_comparison
from worldagen_rl.train.pretrain import pretrain, read_records

SPLITS = ("validation", "test")
#: the recipe groups a cell reads: collection reads env and data, pretraining data, model, loss, optim and
#: train, the evaluations env, model and eval (never ttt, logger or the run's name). A cell's identity (its
#: hash, and what a cell file is compared on) is these groups less :data:`_NOT_IDENTITY`.
CELL_READS = ("env", "data", "model", "loss", "optim", "train", "eval")
#: keys of those groups that say where a cell runs, how fast, or what it shows, not what it computes
_NOT_IDENTITY = (
    "data.store", "data.workers", "train.resume", "train.threads", "train.device", "train.log_every",
    "train.peak_flops", "eval.checkpoint", "eval.split", "eval.seed", "eval.episodes", "eval.workers", "eval.videos",
    "eval.backend",
)
#: what a chained study's train cells read (an evaluation reads :data:`CELL_READS`)
TRAIN_READS = ("env", "data", "model", "loss", "optim", "train")
#: the data keys that decide a store's contents (with the env group)
_COLLECTION_KEYS = ("episodes", "seed", "action_noise", "missed_grasps", "stop_after_success", "keep_failed")
#: the key of a cell file that holds the digest (io.json_digest) of its figures
FIGURES_DIGEST = "figures_sha256"
#: what a regime or arm name may hold: never the "-" that joins them into a cell's name, nor a path's "/" or "."
_NAME = re.compile(r"[A-Za-z0-9_]+")
#: per training run, the wall-clock time each pretraining call started and the step it started from
_JOURNAL = "study_pretrain.jsonl"
#: the start and end of the table that the runner keeps up to date inside the study's README.md
TABLE_START, TABLE_END = "<!-- study-table:start -->", "<!-- study-table:end -->"


@dataclass
class StudyConfig:
    """The schema of a study file (see the module's docstring)."""

    study: str = ""  # the study's name: results under docs/results/<study>/
    recipe: str = ""  # the base recipe of every cell, relative to the study file (empty: the defaults)
    overrides: list[str] = field(default_factory=list)  # key=value over the base recipe, for every cell
    regimes: dict[str, list[str]] = field(default_factory=dict)  # name -> overrides, in the plot's order
    arms: dict[str, list[str]] = field(default_factory=dict)  # name -> overrides
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])  # training seeds
    compare: list[str] = field(default_factory=list)  # the two arms of the paired test (empty: the first two, if any)
    validation_episodes: int = 30  # episodes on validation scenes per cell
    test_episodes: int = 50  # episodes on test scenes per cell
    threads: int = 1  # torch threads per cell (a cell is sized for one core)
    results: str = ""  # cell files and report (empty: docs/results/<study>)
    runs: str = ""  # stores and checkpoints, out of git (empty: runs/studies/<study>)
    dropped: dict[str, str] = field(default_factory=dict)  # cell name -> why it is not run (never pending)
    logger: dict[str, Any] = field(default_factory=dict)  # a recipe's logger keys (empty: the study does not log)
    # a chained study (either key > 0): each training run a chain of cells, collect -> train -> evaluate
    train_chunk: int = 0  # training steps per train cell, each resuming the run (0: the whole run in one cell)
    eval_shard_episodes: int = 0  # episodes per task one evaluation cell plays (0: a split in one cell)


@dataclass(frozen=True)
class CellState:
    """Where a cell stands: ``done``, ``pending``, ``flagged`` (a file not to trust) or ``dropped``.

    Examples:
        >>> CellState("flagged", "test: 100.0% stated, 0.0% in its episodes").line("r-a-s0")
        'r-a-s0                         flagged: test: 100.0% stated, 0.0% in its episodes'
    """

    state: str
    why: str = ""
    result: dict | None = None

    def line(self, name: str) -> str:
        return f"{name:30s} {self.state}{': ' + self.why if self.why else ''}"


@dataclass(frozen=True)
class Cell:
    """One training run of the grid and its two evaluations.

    Examples:
        >>> Cell("demos_10", "nowm", 2).name
        'demos_10-nowm-s2'
    """

    regime: str
    arm: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.regime}-{self.arm}-s{self.seed}"


@dataclass(frozen=True)
class ChainCell:
    """One cell of a chained study: a regime's collection of one task, a training run up to a step, or an
    evaluation of episodes ``[first, last)`` of each task on one split.

    Examples:
        >>> ChainCell("collect", "demos_10", task=3).name
        'demos_10-collect-t3'
        >>> ChainCell("train", "demos_10", "wm", 1, end=2000).name
        'demos_10-wm-s1-train2000'
        >>> ChainCell("eval", "demos_10", "wm", 1, split="test", first=25, last=50, shards=2).name
        'demos_10-wm-s1-test-25-50'
        >>> ChainCell("eval", "demos_10", "wm", 1, split="test", first=0, last=50).name
        'demos_10-wm-s1-test'
    """

    kind: str  # "collect", "train" or "eval"
    regime: str
    arm: str = ""
    seed: int = 0
    task: int = 0  # collect: the task's index
    end: int = 0  # train: the step it trains to
    split: str = ""  # eval: the split, and the episodes of each task it plays
    first: int = 0
    last: int = 0
    shards: int = 1  # eval: how many cells the split is cut into

    @property
    def run(self) -> Cell:
        """The grid's cell (the training run) this cell belongs to."""
        return Cell(self.regime, self.arm, self.seed)

    @property
    def name(self) -> str:
        if self.kind == "collect":
            return f"{self.regime}-collect-t{self.task}"
        if self.kind == "train":
            return f"{self.run.name}-train{self.end}"
        return f"{self.run.name}-{self.split}" + (f"-{self.first}-{self.last}" if self.shards > 1 else "")


class Study:
    """A study file, loaded and checked; builds each cell's recipe and reads its results.

    Args:
        path: the study YAML.
        root: the folder that relative ``results`` / ``runs`` and the default
            ``docs/results/<study>`` live under. Defaults to the current folder.

    Raises:
        RecipeError: one line naming the file and the key, for a bad study file
            or a cell recipe that does not load.
    """

    def __init__(self, path: str | Path, root: str | Path = "."):
        self.path = Path(path)
        if not self.path.is_file():
            raise RecipeError(f"{self.path}: no such study file")
        try:
            loaded = OmegaConf.load(self.path)
            spec = OmegaConf.merge(OmegaConf.structured(StudyConfig), loaded)
        except OmegaConfBaseException as err:
            raise RecipeError(f"{self.path}: {err.full_key or '?'}: {(err.msg or str(err)).splitlines()[0]}") from None
        except Exception as err:  # yaml errors come in many types
            raise RecipeError(f"{self.path}: not valid YAML ({str(err).splitlines()[0]})") from None
        self.spec: StudyConfig = OmegaConf.to_object(spec)
        s = self.spec
        for key, ok, want in (
            ("study", bool(s.study) and s.study.replace("_", "").replace("-", "").isalnum(), "a name (letters, digits, _ or -)"),
            ("regimes", bool(s.regimes), "at least one regime"),
            ("arms", bool(s.arms), "at least one arm"),
            ("seeds", bool(s.seeds) and len(set(s.seeds)) == len(s.seeds), "distinct training seeds"),
            ("validation_episodes", s.validation_episodes >= 0, "a number >= 0"),
            ("test_episodes", s.test_episodes >= 0, "a number >= 0 (0: a pilot on validation scenes only)"),
            ("validation_episodes", s.validation_episodes + s.test_episodes > 0, "some episodes on one split at least"),
            ("threads", s.threads >= 0, "a number >= 0"),
            ("train_chunk", s.train_chunk >= 0, "a number of steps >= 0 (0: each run trained in one cell)"),
            ("eval_shard_episodes", s.eval_shard_episodes >= 0, "a number >= 0 (0: each split in one cell)"),
        ):
            if not ok:
                raise RecipeError(f"{self.path}: {key}: expected {want}")
        for key, names in (("regimes", s.regimes), ("arms", s.arms)):
            for name in names:
                if not isinstance(name, str) or not _NAME.fullmatch(name):
                    raise RecipeError(f"{self.path}: {key}: {name!r}: expected a name of letters, digits and _ "
                                      f"(a cell's name joins regime, arm and seed with -)")
        self.compare = list(s.compare) or list(s.arms)[:2]
        if len(self.compare) == 1 and not s.compare:  # one arm: nothing to pair
            self.compare = []
        elif len(self.compare) != 2 or any(a not in s.arms for a in self.compare):
            raise RecipeError(f"{self.path}: compare: expected two of the arms {list(s.arms)}, got {self.compare}")
        root = Path(root)
        self.results = root / (s.results or f"docs/results/{s.study}")
        self.runs = root / (s.runs or f"runs/studies/{s.study}")
        self.base = (self.path.parent / s.recipe) if s.recipe else None
        # seed by seed: a study cut short has every regime and arm of its first seeds, paired
        self.cells = [Cell(r, a, seed) for seed in s.seeds for r in s.regimes for a in s.arms]
        self._hashes: dict = {}  # Cell -> recipe hash, ("train", Cell) -> training hash
        #: a chained study's cells in the order they run (empty: each cell of the grid is one cell)
        self.chained = bool(s.train_chunk or s.eval_shard_episodes)
        self.chain: list[ChainCell] = []
        self._recipes: dict[tuple, Recipe] = {}
        self._check_distinct()
        if self.chained:
            self.chain = self._make_chain()
        for name, why in s.dropped.items():
            if name not in {c.name for c in [*self.cells, *self.chain]} or not str(why).strip():
                raise RecipeError(f"{self.path}: dropped: {name!r}: expected a cell of the grid and why it is dropped")
        try:  # checked as a recipe's logger keys are
            keys = [f"logger.{k}={'' if v is None else v}" for k, v in s.logger.items()]
            self.logger = load_recipe(None, keys).logger if s.logger else None
        except RecipeError as err:
            raise RecipeError(f"{self.path}: {str(err).removeprefix('<overrides>: ')}") from None
        self._unsealed_said = False
        # the code this process runs: read now, not when a cell ends (the checkout may move on meanwhile)
        self.code = code_version()
        for cell in self.cells:  # every cell's recipe loads before any work
            self.recipe(cell)

    @property
    def units(self) -> list:
        """What runs one at a time and writes one file: the chain's cells, else the grid's."""
        return self.chain if self.chained else self.cells

    def _check_distinct(self) -> None:
        """Refuse a grid two of whose cells would share a file or folder (on a filesystem that ignores case too)."""
        seen: dict[str, Cell] = {}
        for cell in self.cells:
            for where in (self.cell_file(cell), self.run_dir(cell)):
                key = str(where).casefold()
                if key in seen:
                    raise RecipeError(f"{self.path}: cells {seen[key].name} and {cell.name} would share {where}")
                seen[key] = cell

    # -- recipes -------------------------------------------------------------------------------------
    def overrides(self, cell: Cell) -> list[str]:
        """The ``key=value`` list that makes ``cell``'s recipe from the base recipe."""
        return self._overrides(cell, self.run_dir(cell))

    def _overrides(self, cell: Cell, run: Path) -> list[str]:
        s = self.spec
        return [
            *s.overrides, *s.regimes[cell.regime], *s.arms[cell.arm],
            f"train.seed={cell.seed}", f"out_dir={run}", "train.resume=true", "eval.workers=1",
            "eval.videos=0", *([f"train.threads={s.threads}"] if s.threads else []),
        ]

    def recipe(self, cell: Cell, split: str | None = None) -> Recipe:
        """The cell's resolved recipe; with ``split``, the one its evaluation on that split runs."""
        if (cell, split) not in self._recipes:  # loaded once: a chain asks often
            self._recipes[cell, split] = self._recipe(cell, split)
        return self._recipes[cell, split]

    def _recipe(self, cell: Cell, split: str | None) -> Recipe:
        extra = []
        if split is not None:
            episodes = self.spec.validation_episodes if split == "validation" else self.spec.test_episodes
            extra = [f"eval.split={split}", f"eval.episodes={max(episodes, 1)}", f"out_dir={self.run_dir(cell) / split}"]
        cfg = load_recipe(self.base, self.overrides(cell) + extra)
        # the store depends on what is collected only: arms and seeds of one regime share it
        store = self.runs / "stores" / f"{cell.regime}-{_digest(_collection(cfg))}"
        return with_values(cfg, {"data": {"store": str(store)}})

    def recipe_hash(self, cell: Cell) -> str:
        """A hash of what the cell computes (its recipe without paths and speed settings, the episode counts)."""
        if cell not in self._hashes:  # out_dir is no part of it: any folder will do here
            cfg = load_recipe(self.base, self._overrides(cell, self.runs / cell.name))
            data = _identity(recipe_dict(cfg))
            data["study_episodes"] = [self.spec.validation_episodes, self.spec.test_episodes]
            self._hashes[cell] = _digest(data)
        return self._hashes[cell]

    def run_dir(self, cell: Cell) -> Path:
        """The cell's run folder (checkpoints, losses, its evaluations), named by the cell and the hash of what
        it computes: a cell whose recipe changed never resumes the run before it nor reuses its evaluations."""
        if self.chained:  # what it trains: more evaluation episodes never train the run again
            return self.runs / f"{cell.name}-{self._train_hash(cell)}"
        return self.runs / f"{cell.name}-{self.recipe_hash(cell)}"

    def _train_hash(self, cell: Cell) -> str:
        if ("train", cell) not in self._hashes:
            cfg = load_recipe(self.base, self._overrides(cell, self.runs / cell.name))
            self._hashes["train", cell] = _digest(_reads("train", recipe_dict(cfg)))
        return self._hashes["train", cell]

    # -- a chained study's cells -----------------------------------------------------------------------
    def _make_chain(self) -> list[ChainCell]:
        """Every regime's collection, task by task, then per training run (seed by seed, as the grid) its
        train cells up to each chunk's end and its evaluation cells, split by split and shard by shard."""
        s = self.spec
        chain = []
        for regime in s.regimes:
            stores = {str(self.recipe(Cell(regime, a, seed)).data.store) for a in s.arms for seed in s.seeds}
            if len(stores) > 1:
                raise RecipeError(f"{self.path}: regimes: {regime}: its arms collect different stores; in a chained "
                                  f"study (train_chunk, eval_shard_episodes) a regime's cells share one")
            tasks = task_names(self._collect_recipe(regime))
            chain += [ChainCell("collect", regime, task=k) for k in range(len(tasks))]
        episodes = {"validation": s.validation_episodes, "test": s.test_episodes}
        for cell in self.cells:
            train = self.recipe(cell).train
            chunk = s.train_chunk or train.steps
            if chunk < train.steps and chunk % train.checkpoint_every:
                raise RecipeError(f"{self.path}: train_chunk: {chunk} is not a multiple of cell {cell.name}'s "
                                  f"train.checkpoint_every ({train.checkpoint_every}): a train cell ends at a checkpoint")
            states = list(self.recipe(cell).eval.init_states)
            if s.test_episodes and states and len(states) != s.test_episodes:  # a shard is a range of them
                raise RecipeError(f"{self.path}: test_episodes: {s.test_episodes}, but cell {cell.name}'s "
                                  f"eval.init_states names {len(states)} initial states: give one per test episode")
            ends = [*range(chunk, train.steps, chunk), train.steps]
            chain += [ChainCell("train", cell.regime, cell.arm, cell.seed, end=end) for end in ends]
            for split in SPLITS:
                n = episodes[split]
                firsts = range(0, n, s.eval_shard_episodes or max(n, 1))
                chain += [ChainCell("eval", cell.regime, cell.arm, cell.seed, split=split, first=a,
                                    last=min(a + (s.eval_shard_episodes or n), n), shards=len(firsts)) for a in firsts]
        return chain

    def _collect_recipe(self, regime: str) -> Recipe:
        return self.recipe(Cell(regime, next(iter(self.spec.arms)), self.spec.seeds[0]))

    def chain_recipe(self, cell: ChainCell) -> Recipe:
        """The resolved recipe a chain cell runs (a collection: that of its regime's first cell)."""
        if cell.kind == "collect":
            return self._collect_recipe(cell.regime)
        return self.recipe(cell.run, cell.split or None)

    def depends(self, cell: ChainCell) -> list[ChainCell]:
        """The cells ``cell`` runs after: a regime's first train cell after its collections, a train cell after
        the one before it, an evaluation after its run's last train cell."""
        trains = [c for c in self.chain if c.kind == "train" and c.run == cell.run]
        if cell.kind == "eval":
            return trains[-1:]
        if cell.kind == "train" and trains.index(cell):
            return [trains[trains.index(cell) - 1]]
        if cell.kind == "train":
            return [c for c in self.chain if c.kind == "collect" and c.regime == cell.regime]
        return []

    def shard(self, cell: ChainCell) -> dict | None:
        """What an evaluation cell plays: its split, episodes ``[first, last)`` of each task, and the split's total."""
        if cell.kind != "eval":
            return None
        total = self.spec.validation_episodes if cell.split == "validation" else self.spec.test_episodes
        return {"split": cell.split, "first": cell.first, "last": cell.last, "of": total}

    def reads(self, cell: ChainCell) -> dict:
        """What a chain cell reads of its recipe, in full: a collection the env and data groups, a train cell
        those that build and train the model too, an evaluation :data:`CELL_READS`."""
        groups = {"collect": ("env", "data"), "train": TRAIN_READS}.get(cell.kind, CELL_READS)
        cfg = recipe_dict(self.chain_recipe(cell))
        return {k: v for k, v in cfg.items() if k in groups}

    def chain_digest(self, cell: ChainCell) -> str:
        """The sha256 of what the cell computes: its reads less where and how fast (:func:`_reads`), its task,
        step or episodes."""
        what = {"collect": {"task": cell.task}, "train": {"end": cell.end}}.get(cell.kind) or self.shard(cell)
        return json_digest({"reads": _reads(cell.kind, self.reads(cell)), **what})

    def _chain_difference(self, cell: ChainCell, result: dict) -> str | None:
        if "recipe" not in result:
            return "no recipe recorded"
        why = _recipe_difference(flat_keys(_reads(cell.kind, result["recipe"])),
                                 flat_keys(_reads(cell.kind, self.reads(cell))))
        if why is None and cell.kind == "eval" and result.get("shard") != self.shard(cell):
            why = f"played {result.get('shard')}, the study asks {self.shard(cell)}"
        return why

    def difference(self, cell: Cell, result: dict) -> str | None:
        """How a cell file's run differs from what the study asks of that cell, or ``None``.

        Compares the recorded recipe with today's key by key, on what the cell reads
        (:data:`CELL_READS`; paths and speed settings aside): a key the schema gained since is
        the same run if today's value is its default, so a new option does not void finished
        cells, and a setting no cell reads (``ttt.*``) is not compared. The episode counts
        must match too.
        """
        if "recipe" not in result:
            return "no recipe recorded"
        current = flat_keys(_identity(recipe_dict(self.recipe(cell))))
        if (why := _recipe_difference(flat_keys(_identity(result["recipe"])), current)) is not None:
            return why
        asked = {"validation": self.spec.validation_episodes, "test": self.spec.test_episodes}
        for split, episodes in asked.items():
            played = result.get("figures", {}).get(split, {}).get("episodes", 0)
            if played != episodes:
                return f"{split}: {played} episodes in the cell, the study asks {episodes}"
        return None

    def cell_file(self, cell: Cell) -> Path:
        return self.results / "cells" / f"{cell.name}.json"

    # -- results -------------------------------------------------------------------------------------
    def status(self, cell: Cell) -> CellState:
        """Where ``cell`` stands, from its file: done, pending (no file, or another recipe's result),
        flagged (a file not to trust: its figures edited, another cell's result) or dropped.

        A file from before cells carried a digest of their figures is read with a one-line notice.
        """
        path = self.cell_file(cell)
        chained = isinstance(cell, ChainCell)
        if not path.is_file():
            for name in (cell.name, *([cell.run.name] if chained and cell.kind != "collect" else [])):
                if name in self.spec.dropped:
                    return CellState("dropped", self.spec.dropped[name])
            return CellState("pending", "no result yet")
        try:
            result = json.loads(path.read_text())
            named = result["cell"]["name"]
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError):
            return CellState("flagged", "not a cell result")
        if named != cell.name or result.get("study") != self.spec.study:
            return CellState("flagged", f"holds the result of cell {named} of study {result.get('study')}")
        fault = figures_fault(result) if not chained or cell.kind == "eval" else _digest_fault(result)
        if fault is not None:
            return CellState("flagged", fault, result)
        why = self._chain_difference(cell, result) if chained else self.difference(cell, result)
        if why is not None:
            return CellState("pending", f"its file holds another recipe's result ({why})", result)
        if chained and cell.kind == "eval" and (trained := self.finished(self.depends(cell)[0])) is not None \
                and trained.get("weights_sha256") != result.get("weights_sha256"):
            return CellState("flagged", f"measured weights {str(result.get('weights_sha256'))[:12]}, "
                                        f"not those {self.depends(cell)[0].name} trained "
                                        f"({str(trained.get('weights_sha256'))[:12]})", result)
        if FIGURES_DIGEST not in result:
            if not self._unsealed_said:
                self._unsealed_said = True
                warnings.warn(f"{path}: no digest of its figures (written before cells had one), read as it is; "
                              f"`worldagen study {self.path} --seal` adds it", stacklevel=2)
            return CellState("done", "unsealed: no digest of its figures", result)
        return CellState("done", "", result)

    def finished(self, cell: Cell) -> dict | None:
        """The cell's result if its file holds a trusted, finished result of this cell's recipe, else ``None``."""
        state = self.status(cell)
        return state.result if state.state == "done" else None

    def pending(self) -> list:
        return [c for c in self.units if self.status(c).state == "pending"]


def figures_fault(result: dict) -> str | None:
    """What is wrong with a cell result's figures, or ``None``: each split's rate and interval must be
    those of its own episodes, and the figures those their digest was made from (where the file has one).

    Examples:
        >>> figures = {"test": {"success": 1.0, "low": 0.0, "high": 1.0, "episodes": 1, "per_episode": [[5, False]]}}
        >>> figures_fault({"figures": figures})
        'test: 100.0% stated, 0.0% in its episodes'
        >>> figures["test"].update(success=0.0, low=0.0, high=0.793)
        >>> figures_fault({"figures": figures, FIGURES_DIGEST: json_digest(figures)}) is None
        True
    """
    figures = result.get("figures")
    if not isinstance(figures, dict):
        return "no figures"
    try:
        for split, f in figures.items():
            rate = SuccessRate.of(ok for _, ok in f["per_episode"])
            stated = (f["episodes"], f["success"], f["low"], f["high"])
            if stated[0] != rate.episodes or any(abs(a - b) > 1e-3 for a, b in zip(stated[1:], (rate.rate, rate.low, rate.high))):
                return f"{split}: {100 * f['success']:.1f}% stated, {100 * rate.rate:.1f}% in its episodes"
    except (KeyError, TypeError, ValueError):
        return "figures not in a cell result's form"
    digest = result.get(FIGURES_DIGEST)
    if digest is not None and digest != json_digest(figures):
        return f"its figures are not those its {FIGURES_DIGEST} was made from (edited since it was written)"
    return None


def seal(result: dict) -> dict:
    """``result`` with the digest of its figures (the figures themselves untouched).

    Examples:
        >>> sealed = seal({"figures": {"test": {"success": 0.5}}})
        >>> sealed[FIGURES_DIGEST] == json_digest({"test": {"success": 0.5}})
        True
    """
    return {**result, FIGURES_DIGEST: json_digest(result["figures"])}


def _preset_value(stored: dict, key: str, value) -> bool:
    """Whether a model key recorded as ``None`` (the schema before the model group was WorldAgenConfig's own:
    "the preset's value") stands for ``value``, the value that preset gives it."""
    if not key.startswith("model.") or stored.get(key, 0) is not None:
        return False
    name = key.removeprefix("model.")
    preset = PRESET_VALUES.get(stored.get("model.preset", "tiny"), {})
    default = WorldAgenConfig.__dataclass_fields__.get(name)
    return default is not None and preset.get(name, default.default) == value


def _recipe_difference(stored: dict, current: dict) -> str | None:
    """How a recorded recipe's flat keys differ from today's, or ``None``: a key the schema gained since is
    the same run where today's value is its default, and a model key recorded as ``None`` stands for its
    preset's value (:func:`_preset_value`)."""
    for key in changed_keys(stored, current):
        if key not in current:
            return f"{key}: in the cell's recipe, not in today's schema"
        if key not in stored:
            return f"{key}: {current[key]!r} in the study, absent (the default) in the cell"
        if not _preset_value(stored, key, current[key]):
            return f"{key}: {stored[key]!r} in the cell, {current[key]!r} in the study"
    return None


def _digest_fault(result: dict) -> str | None:
    """A collection's or training's cell file: whether its figures are those its digest was made from."""
    if not isinstance(result.get("figures"), dict) or FIGURES_DIGEST not in result:
        return "no figures, or no digest of them"
    if result[FIGURES_DIGEST] != json_digest(result["figures"]):
        return f"its figures are not those its {FIGURES_DIGEST} was made from (edited since it was written)"
    return None


def _reads(kind: str, data: dict) -> dict:
    """What a chain cell of ``kind`` computes from a recipe's groups ``data``: a collection its store's
    settings (:func:`_collection`), a train cell :data:`TRAIN_READS`, an evaluation :data:`CELL_READS`, each
    without where or how fast it runs (:data:`_NOT_IDENTITY`).

    Examples:
        >>> _reads("train", {"eval": {"episodes": 3}, "train": {"steps": 2, "threads": 1}})
        {'train': {'steps': 2}}
    """
    if kind == "collect":
        return {"env": json.loads(json.dumps(data["env"])),
                "data": {k: data["data"][k] for k in _COLLECTION_KEYS if k in data["data"]}}
    identity = _identity(data)
    return {k: v for k, v in identity.items() if k in TRAIN_READS} if kind == "train" else identity


def _identity(data: dict) -> dict:
    """What a cell reads of a resolved recipe (:data:`CELL_READS`), without where or how fast it runs.

    Examples:
        >>> sorted(_identity({"run_name": "x", "ttt": {"steps": 1}, "train": {"steps": 2, "threads": 1}}))
        ['train']
    """
    data = json.loads(json.dumps({k: v for k, v in data.items() if k in CELL_READS}))
    for key in _NOT_IDENTITY:
        _drop(data, key)
    return data


def _digest(data: Any) -> str:
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()[:12]


def _drop(data: dict, dotted: str) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        data = data.get(p, {})
    data.pop(last, None)


def _collection(cfg: Recipe) -> dict:
    """What decides a store's contents: the env group and the collection settings."""
    data = recipe_dict(cfg.data)
    return {"env": recipe_dict(cfg.env), "data": {k: data[k] for k in _COLLECTION_KEYS}}


def code_version(root: str | Path = ".") -> dict:
    """The commit, the package's git tree hash (what the code is) and whether it has uncommitted changes.

    Outside a git checkout every field is ``None`` / ``False``.
    """
    package = Path(__file__).resolve().parents[1]

    def git(*args) -> str:
        try:
            return subprocess.run(["git", *args], cwd=package, capture_output=True, text=True, check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    top = git("rev-parse", "--show-toplevel")
    if not top:
        return {"commit": None, "tree": None, "dirty": False}
    rel = package.relative_to(Path(top).resolve()).as_posix()
    return {
        "commit": git("rev-parse", "HEAD") or None,
        "tree": git("rev-parse", f"HEAD:{rel}") or None,
        "dirty": bool(git("status", "--porcelain", "--", rel)),
    }


@contextlib.contextmanager
def _claim(path: Path) -> Iterator[bool]:
    """Hold an exclusive lock on ``path`` (released by the OS if the process dies); yields whether it was free."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        try:
            yield True
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _split_figures(result: dict) -> dict:
    """The small part of an ``eval.json`` that a cell keeps: the rate and every episode's seed and outcome."""
    tasks = result["tasks"]
    episodes = [[e["seed"], bool(e["success"])] for task in tasks for e in task["per_episode"]]
    rate = SuccessRate.of(ok for _, ok in episodes)
    return {
        "success": rate.rate, "low": rate.low, "high": rate.high, "episodes": rate.episodes,
        "first_seed": tasks[0]["first_seed"], "episode_length": sum(t["episode_length"] for t in tasks) / len(tasks),
        "per_episode": episodes,  # [scene seed, success]
    }


def _checkpoint_step(ckpt: Path | None) -> int:
    return int(ckpt.name.removeprefix("step-")) if ckpt is not None else 0


def _note_start(run: Path) -> None:
    """Append to the run's journal the step a pretraining call starts from and the wall-clock time."""
    run.mkdir(parents=True, exist_ok=True)
    with open(run / _JOURNAL, "a") as f:
        f.write(json.dumps({"step": _checkpoint_step(latest_checkpoint(run)), "time": time.time()}) + "\n")


def _run_throughput(run: Path, units_per_step: int) -> float | None:
    """Units per second of the whole run, killed and resumed or not: over each pretraining call of the
    journal, the steps from where it started to the checkpoint the next call started from (the last
    one, for the last call), over the wall time until that checkpoint was written. Steps a kill lost
    count neither way. ``None`` without a journal (a run from before it)."""
    journal = run / _JOURNAL
    if not journal.is_file():
        return None
    starts = read_records(journal)
    ends = [e["step"] for e in starts[1:]] + [_checkpoint_step(latest_checkpoint(run))]
    steps = seconds = 0.0
    for start, end in zip(starts, ends):
        ckpt = run / "checkpoints" / f"step-{end:06d}"
        if end <= start["step"] or not ckpt.is_dir():
            continue
        written = max(f.stat().st_mtime for f in ckpt.rglob("*") if f.is_file())
        if written > start["time"]:
            steps += end - start["step"]
            seconds += written - start["time"]
    return steps * units_per_step / seconds if seconds else None


def _run_losses(run: Path) -> dict:
    """The loss terms of the run's last record in ``losses.jsonl`` (the last step's, whichever call trained it)."""
    records = read_records(run / "losses.jsonl") if (run / "losses.jsonl").is_file() else []
    return {k: v for k, v in records[-1].items() if k.startswith("loss_")} if records else {}


def run_cell(study: Study, cell: Cell, *, progress: bool = True) -> dict:
    """Collect (or reuse), pretrain (or resume) and evaluate one cell; returns its result (not yet written).

    The training figures (last losses, units per second) are the whole run's, read back from the run
    folder: a cell resumed after a kill records those of the run it finished, not of its last call alone.
    """
    cfg = study.recipe(cell)
    if study.spec.threads:
        torch.set_num_threads(study.spec.threads)
    seconds = {}
    t = time.perf_counter()
    run_collect(cfg, progress=progress)
    seconds["collect"] = time.perf_counter() - t
    t = time.perf_counter()
    run = Path(cfg.out_dir)
    _note_start(run)
    train = pretrain(cfg, progress=progress)
    seconds["pretrain"] = time.perf_counter() - t
    units_per_s = _run_throughput(run, cfg.data.batch_size * cfg.model.units * len(task_names(cfg)))
    figures = {}
    episodes = {"validation": study.spec.validation_episodes, "test": study.spec.test_episodes}
    splits = [s for s in SPLITS if episodes[s] > 0]
    for split in splits:
        t = time.perf_counter()
        scfg = study.recipe(cell, split)
        saved = Path(scfg.out_dir) / "eval" / "cell_eval.json"
        if saved.is_file():  # a killed cell's finished split
            result = json.loads(saved.read_text())
        else:
            result = run_eval(scfg, progress=progress, checkpoint=str(cfg.out_dir))
            write_atomic(saved, json.dumps(result))
        figures[split] = _split_figures(result)
        seconds[split] = time.perf_counter() - t
    return {
        "study": study.spec.study,
        "cell": {"regime": cell.regime, "arm": cell.arm, "seed": cell.seed, "name": cell.name},
        "recipe_hash": study.recipe_hash(cell),
        "code": study.code,
        "figures": figures,
        "train": {"steps": train["steps"], "losses": _run_losses(run) or train["losses"],
                  "units_per_s": round(train["units_per_s"] if units_per_s is None else units_per_s, 1)},
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "host": socket.gethostname(),
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "overrides": study.overrides(cell),
        "recipe": recipe_dict(cfg),
    }


# -- a chained study's cells ---------------------------------------------------------------------------
def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _command() -> str:
    return " ".join(shlex.quote(a) for a in [Path(sys.executable).name, "-m", "worldagen_rl", *sys.argv[1:]])


def _step_weights(run: Path, step: int) -> str | None:
    """The sha256 of the weights of the run's checkpoint at ``step`` (a policy's ``weights_digest``), or ``None``."""
    file = run / "checkpoints" / f"step-{step:06d}" / "model.safetensors"
    return sha256_file(file) if file.is_file() else None


def _train_to(cfg: Recipe, end: int, *, progress: bool) -> dict:
    """Collect what is missing of the run's store, then train the run from its last checkpoint to step ``end``
    (a checkpoint: the run's own schedule, ``train.steps``, cut there); nothing where that checkpoint exists.
    Returns the step it started from and the pretraining's summary (``None``: nothing trained)."""
    run = Path(cfg.out_dir)
    start = _checkpoint_step(latest_checkpoint(run)) if (run / "checkpoints").is_dir() else 0
    # trained where ``last`` has reached the step (a checkpoint renamed into place before a kill moved ``last``
    # to it is trained again: the resume starts from ``last``)
    if start >= end and _step_weights(run, end) is not None:
        return {"from_step": end, "summary": None}
    if start > end:
        raise RecipeError(f"{run}: holds checkpoints past step {end} but not step {end} itself; "
                          f"move the run folder away to train it again")
    run_collect(cfg, progress=progress)  # a machine that started empty: the store again, from the same seeds
    _note_start(run)
    summary = pretrain(cfg, progress=progress, stop_after=None if end >= cfg.train.steps else end - start)
    if _step_weights(run, end) is None:
        raise RecipeError(f"{run}: pretraining stopped at step {summary['steps']}, before the checkpoint of step {end}")
    return {"from_step": start, "summary": summary}


def _play_shard(scfg: Recipe, checkpoint: Path, first: int, last: int, *, progress: bool) -> dict:
    """Episodes ``[first, last)`` of each task of ``scfg``'s split, each the episode the whole split's
    evaluation (:func:`~worldagen_rl.acting.evaluate.run_eval`) plays with that seed: the same env build
    (the task's first seed), scenes and initial states. Returns ``run_eval``'s ``tasks`` rows."""
    from worldagen_rl.acting.policy_env import load_checked_policy
    from worldagen_rl.acting.rollout import eval_task, play_episodes

    def shard(cfg, policy, task, seeds, **kwargs):
        return play_episodes(cfg, policy, task, list(seeds)[first:last], scene_seed=int(seeds[0]), **kwargs)

    torch.manual_seed(eval_seed(scfg))  # as run_eval seeds
    policy, _ = load_checked_policy(scfg, str(checkpoint))
    rows = []
    for task_i, task in enumerate(task_names(scfg)):
        result, _, rollouts = eval_task(scfg, policy, task_i, keep_rollouts=4 if scfg.eval.world_step else 0,
                                        progress=progress, play=shard)
        if scfg.eval.world_step and rollouts:
            result.world_model_error = policy.world_model_error(rollouts)[0].value
        rows.append({**result.summary(), "split": scfg.eval.split, "first_seed": eval_seed(scfg) + 1000 * task_i,
                     "policy_sha256": policy.weights_digest})
    return {"tasks": rows}


def run_chain_cell(study: Study, cell: ChainCell, *, progress: bool = True) -> dict:
    """Run one cell of a chained study (resuming whatever of it is on disk); returns its result (not yet written).

    A collection fills its task's store; a train cell trains its run from the last checkpoint to its chunk's
    end; an evaluation plays its shard of the final weights. Where a machine started empty, a train or
    evaluation cell first makes again what it reads (the store from its seeds, the run from its last
    checkpoint there, else from step 0: the same stream), which its ``seconds`` then include.
    """
    cfg = study.chain_recipe(cell)
    if study.spec.threads:
        torch.set_num_threads(study.spec.threads)
    record = {"load_before": _load()}
    t = time.perf_counter()
    if cell.kind == "collect":
        (report,) = run_collect(cfg, tasks=[cell.task], progress=progress)
        done = report.to_dict()
        figures = {k: done[k] for k in ("env_name", "episodes_in_store", "episodes_before", "attempts", "successes",
                                        "steps", "steps_per_second")}
        store = store_paths(cfg)[cell.task]
        record["store_sha256"] = json_digest(json.loads((store / "meta.json").read_text()))
    elif cell.kind == "train":
        run = Path(cfg.out_dir)
        trained = _train_to(cfg, cell.end, progress=progress)
        records = [r for r in read_records(run / "losses.jsonl") if r["step"] <= cell.end] \
            if (run / "losses.jsonl").is_file() else []
        summary = trained["summary"] or {}
        figures = {"steps": cell.end, "from_step": trained["from_step"],
                   "losses": {k: v for k, v in records[-1].items() if k.startswith("loss_")} if records else {},
                   "units_per_s": round(summary.get("units_per_s", 0.0), 1)}
        record["weights_sha256"] = _step_weights(run, cell.end)
    else:
        run = Path(cfg.out_dir).parent  # the split's folder is inside the run's
        final = study.depends(cell)[0].end
        _train_to(study.recipe(cell.run), final, progress=progress)  # nothing where the final checkpoint is there
        out = run / f"{cell.split}-{cell.first}-{cell.last}"
        saved = out / "cell_eval.json"
        weights = _step_weights(run, final)
        result = json.loads(saved.read_text()) if saved.is_file() else None
        if result is None or result["tasks"][0]["policy_sha256"] != weights:  # a killed cell's finished shard
            result = _play_shard(cfg, run / "checkpoints" / f"step-{final:06d}", cell.first, cell.last,
                                 progress=progress)
            out.mkdir(parents=True, exist_ok=True)
            write_atomic(saved, json.dumps(result))
        figures = {cell.split: _split_figures(result)}
        record["weights_sha256"] = result["tasks"][0]["policy_sha256"]
        record["shard"] = study.shard(cell)
        record["per_task"] = [{k: r[k] for k in ("task", "success", "episodes", "seconds", "episode_length",
                                                 "world_model_error")} for r in result["tasks"]]
    return {
        "study": study.spec.study,
        "cell": {"kind": cell.kind, "name": cell.name, "regime": cell.regime,
                 **({"arm": cell.arm, "seed": cell.seed} if cell.kind != "collect" else {"task": cell.task})},
        "figures": figures,
        **record,
        "seconds": round(time.perf_counter() - t, 1),
        "peak_memory_mb": round(peak_memory_mb(), 1),
        "load_after": _load(),
        "host": socket.gethostname(),
        "processor": platform.processor() or platform.machine(),
        "command": _command(),
        "code": study.code,
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "recipe_sha256": study.chain_digest(cell),
        "recipe": study.reads(cell),
    }


def _commit(path: Path, message: str) -> None:
    """Commit one file (only it: whatever else is staged or changed stays as it is)."""
    path = path.resolve()  # git runs in the file's folder: a path relative to elsewhere would not name it
    try:
        for args in (["add", "--", str(path)], ["commit", "-q", "-m", message, "--", str(path)]):
            subprocess.run(["git", *args], cwd=path.parent, check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as err:
        said = (getattr(err, "stderr", "") or str(err)).strip().splitlines()
        print(f"study: could not commit {path} ({said[0] if said else err}); the file is written", file=sys.stderr)


def run_study(
    study: Study,
    *,
    commit: bool = False,
    progress: bool = True,
    execute: Callable[[Study, Cell], dict] | None = None,
    limit: int | None = None,
) -> dict:
    """Run every pending cell this process can claim, writing (and optionally committing) each cell file.

    Args:
        commit: ``git commit`` each cell file as it is written.
        execute: runs one cell (defaults to :func:`run_cell`); tests pass a wrapper.
        limit: stop after this many cells (``None``: all).

    Returns:
        the report built from the cell files (:func:`build_report`), also written to ``<results>/``.
    """
    if study.chained:
        return _run_chain(study, commit=commit, progress=progress, execute=execute, limit=limit)
    execute = execute or (lambda s, c: run_cell(s, c, progress=progress))
    _check_envs(study)
    done = 0
    logger = None
    for cell in study.cells:
        if limit is not None and done >= limit:
            break
        state = study.status(cell)
        if state.state == "flagged":  # evidence to look at, never run over
            print(f"study: {cell.name}: flagged ({state.why}); its file is left as it is: restore it from git, "
                  f"or remove it to run the cell again")
        if state.state != "pending":
            continue
        with _claim(study.runs / "locks" / f"{cell.name}.lock") as mine:
            if not mine or study.status(cell).state != "pending":  # another runner has it, or just finished it
                continue
            _supersede(study, cell, state)
            print(f"study {study.spec.study}: cell {cell.name} ({study.cells.index(cell) + 1}/{len(study.cells)})")
            logger = _write_cell(study, cell, execute(study, cell), commit=commit, logger=logger)
            done += 1
    report = build_report(study)
    return write_report(study) if report["cells"] else report


#: seconds a runner of a chained study waits before looking again where every cell left is another's or after one
POLL_SECONDS = 10.0


def _run_chain(study: Study, *, commit: bool, progress: bool, execute, limit: int | None) -> dict:
    """:func:`run_study` for a chained study: pass over the chain running each pending cell whose cells before
    it (:meth:`Study.depends`) are done and that no other runner holds, until nothing is left that this runner
    can run; while another runner holds a cell, it waits for it (every ``POLL_SECONDS``) and looks again."""
    execute = execute or (lambda s, c: run_chain_cell(s, c, progress=progress))
    _check_envs(study)
    done, said = 0, set()
    while limit is None or done < limit:
        ran = held = False
        for cell in study.chain:
            if limit is not None and done >= limit:
                break
            state = study.status(cell)
            if state.state == "flagged" and cell not in said:
                said.add(cell)
                print(f"study: {cell.name}: flagged ({state.why}); its file is left as it is: restore it from git, "
                      f"or remove it to run the cell again (the cells after it wait)")
            if state.state != "pending" or any(study.status(d).state != "done" for d in study.depends(cell)):
                continue
            with _claim(study.runs / "locks" / f"{cell.name}.lock") as mine:
                held |= not mine
                if not mine or study.status(cell).state != "pending":  # another runner has it, or just finished it
                    continue
                _supersede(study, cell, state)
                print(f"study {study.spec.study}: cell {cell.name} ({study.chain.index(cell) + 1}/{len(study.chain)})")
                _write_cell(study, cell, execute(study, cell), commit=commit, logger=None)
                done += 1
                ran = True
        if not ran and not held:
            break
        if not ran:
            time.sleep(POLL_SECONDS)
    report = build_report(study)
    return write_report(study) if report["cells"] else report


def _supersede(study: Study, cell: Cell, state: CellState) -> None:
    """Move a cell file that holds another recipe's run to ``cells/superseded/`` (kept, never overwritten)."""
    if state.result is None:
        return
    old = study.cell_file(cell)  # cells/superseded/ is outside the report's files
    kept = old.parent / "superseded" / f"{cell.name}-{state.result.get('finished', 'unknown').replace(':', '')}.json"
    kept.parent.mkdir(exist_ok=True)
    os.replace(old, kept)
    print(f"study: {cell.name}: {state.why}; running it again (the old file kept as {kept})")


def _write_cell(study: Study, cell: Cell, result: dict, *, commit: bool, logger):
    """Seal and write a finished cell's file, say its figures, log and (with ``commit``) commit it; returns the
    study's logger (made on the first cell that logs)."""
    result = seal(result)
    path = study.cell_file(cell)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(result, indent=1))
    kind = getattr(cell, "kind", "eval")
    f = result["figures"]
    if kind == "collect":
        said = short = f"{f['episodes_in_store']} demonstrations in the store ({f['attempts']} attempts)"
    elif kind == "train":
        said = short = f"steps {f['from_step']}-{f['steps']}, weights {str(result.get('weights_sha256'))[:12]}"
    else:
        said = ", ".join(f"{split} {100 * r['success']:.1f}% [{100 * r['low']:.1f}, {100 * r['high']:.1f}] "
                         f"over {r['episodes']} scenes" for split, r in f.items())
        short = ", ".join(f"{split} {round(100 * r['success'])}% of {r['episodes']}" for split, r in f.items())
    seconds = f" ({result['seconds']:.0f} s)" if isinstance(result.get("seconds"), (int, float)) else ""
    print(f"study: {cell.name}: {said}; wrote {path}")
    if study.logger is not None and isinstance(cell, Cell):  # a chained study's figures are pooled, not logged
        logger = logger or make_logger(study.logger, study.runs, "study")
        log_cell(logger, cell, result)
    if commit:
        _commit(path, f"study {study.spec.study}: cell {cell.name}: {short}{seconds}")
    return logger


def _check_envs(study: Study) -> None:
    """The envs of the pending cells exist and have the cameras asked for, before any work."""
    checked = set()
    for cell in study.pending():
        cfg = study.chain_recipe(cell) if isinstance(cell, ChainCell) else study.recipe(cell)
        key = json.dumps(recipe_dict(cfg.env), sort_keys=True)
        if key not in checked:
            check_env(cfg, f"{study.path} (cell {cell.name})")
            checked.add(key)


def _collect_on_worker(cfg: Recipe) -> str:
    """One Ray task: collect (or find complete) the store a regime's cells share; returns its path."""
    run_collect(cfg, progress=False)
    return str(cfg.data.store)


def _cell_on_worker(study: Study, cell: Cell, store: str | None = None) -> dict:
    """One Ray task: :func:`run_cell` on this worker, the result saying where it ran (not written here).

    ``store`` is the result of the task that collected the cell's store: Ray starts the cell once it is
    there, so that two cells of one regime never write the same store at once.
    """
    return {**run_cell(study, cell, progress=False), "worker": worker_info()}


def run_study_on_ray(study: Study, *, commit: bool = False, progress: bool = True, limit: int | None = None,
                     max_retries: int = 3) -> dict:
    """``--backend ray``: every pending cell this driver can claim as a Ray task; the driver alone writes and commits.

    Each cell is :func:`run_cell` on a Ray worker (``RAY_ADDRESS``'s cluster, else a local one), reserving
    ``threads`` CPUs (one where the study sets 0), started once the store its regime shares is collected
    (one task per store, which the cells depend on); a cell whose worker dies is run again (``max_retries``),
    resuming from its run folder where the worker sees the same ``runs`` folder (one host, or a shared
    filesystem). The driver claims each cell's lock before it is sent, holds it until the cell's file is
    written, and writes, logs and commits the files as the cells finish (``ray.wait``; the bar advances per
    cell): a driver killed and run again skips the finished cells and runs the rest, as a local runner does.
    Each cell file records its worker's host and processor under ``worker``.

    Returns:
        the report built from the cell files (:func:`build_report`), also written to ``<results>/``.
    """
    connect(None, "study --backend ray")
    _check_envs(study)
    options = {"num_cpus": max(study.spec.threads, 1), "max_retries": max_retries, "retry_exceptions": False}
    remote = ray.remote(_cell_on_worker).options(**options)
    collect = ray.remote(_collect_on_worker).options(**options)
    stores: dict[str, Any] = {}  # store path -> the task that collects it, once for all the cells that read it
    refs: dict = {}
    logger = None
    with contextlib.ExitStack() as locks:
        for cell in study.cells:
            if limit is not None and len(refs) >= limit:
                break
            state = study.status(cell)
            if state.state == "flagged":
                print(f"study: {cell.name}: flagged ({state.why}); its file is left as it is: restore it from git, "
                      f"or remove it to run the cell again")
            if state.state != "pending":
                continue
            if not locks.enter_context(_claim(study.runs / "locks" / f"{cell.name}.lock")) \
                    or study.status(cell).state != "pending":  # another runner has it, or just finished it
                continue
            _supersede(study, cell, state)
            cfg = study.recipe(cell)
            if str(cfg.data.store) not in stores:
                stores[str(cfg.data.store)] = collect.remote(cfg)
            refs[remote.remote(study, cell, stores[str(cfg.data.store)])] = cell
        print(f"study {study.spec.study}: {len(refs)} cells sent to Ray: {', '.join(c.name for c in refs.values())}")
        waiting = list(refs)
        bar = tqdm(total=len(refs), desc=f"study {study.spec.study} (ray)", unit="cell", disable=not progress,
                   dynamic_ncols=True)
        try:
            while waiting:
                ready, waiting = ray.wait(waiting, num_returns=1)
                for ref in ready:
                    logger = _write_cell(study, refs[ref], ray.get(ref), commit=commit, logger=logger)
                    bar.update(1)
        except BaseException:
            for ref in waiting:
                ray.cancel(ref, force=True)
            raise
        finally:
            bar.close()
    report = build_report(study)
    return write_report(study) if report["cells"] else report


def log_cell(logger, cell: Cell, result: dict) -> None:
    """Log a finished cell's figures: ``<split>/<regime>/<arm>/success`` (and ``_low``, ``_high``) and its
    training's ``train/<regime>/<arm>/units_per_s`` and last losses, each at the cell's training seed as step.

    Examples:
        >>> import tempfile
        >>> from worldagen_rl.recipe import LoggerConfig
        >>> out = Path(tempfile.mkdtemp())
        >>> logger = make_logger(LoggerConfig(backend="csv", project="p"), out, "study")
        >>> figures = {"test": {"success": 0.5, "low": 0.1, "high": 0.9}}
        >>> log_cell(logger, Cell("r", "a", 2), {"figures": figures, "train": {"units_per_s": 9.0, "losses": {}}})
        >>> (out / "logs" / "study" / "scalars" / "test" / "r" / "a" / "success.csv").read_text().strip()
        '2,0.5'
    """
    group = f"{cell.regime}/{cell.arm}"
    for split, f in result["figures"].items():
        for key, name in (("success", "success"), ("low", "success_low"), ("high", "success_high")):
            logger.log_scalar(f"{split}/{group}/{name}", f[key], step=cell.seed)
    train = result.get("train", {})
    for key, value in {"units_per_s": train.get("units_per_s"), **train.get("losses", {})}.items():
        if value is not None:
            logger.log_scalar(f"train/{group}/{key}", value, step=cell.seed)


def run_jobs(study_path: str, jobs: int, args: list[str]) -> int:
    """``--jobs N``: N runner processes on one study (each claims cells by lock); the exit code of the worst."""
    cmd = [sys.executable, "-m", "worldagen_rl", "study", study_path, *args]
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    procs = []
    for i in range(jobs):
        procs.append(subprocess.Popen(cmd, env=env))
        time.sleep(2.0)  # let the first claim its cell before the next looks
    return max(p.wait() for p in procs)


# -- the report ----------------------------------------------------------------------------------------
def _pool(results: list[dict], split: str) -> SuccessRate:
    return SuccessRate.of(ok for r in results if split in r["figures"] for _, ok in r["figures"][split]["per_episode"])


def _paired(a: list[dict], b: list[dict], split: str) -> dict:
    """Exact McNemar over the (training seed, scene) pairs of the training seeds both arms have on ``split``
    (:func:`~worldagen_rl.acting.metrics.paired_comparison`); a cell's scenes that the other arm's cell of its
    seed did not play are an :class:`~worldagen_rl.errors.UnmatchedEpisodesError`."""
    both = {r["cell"]["seed"] for r in a if split in r["figures"]} & {r["cell"]["seed"] for r in b if split in r["figures"]}

    def rows(arm):
        return [{"training seed": r["cell"]["seed"], "scene": seed, "success": ok} for r in arm
                if r["cell"]["seed"] in both for seed, ok in r["figures"].get(split, {}).get("per_episode", [])]

    test = paired_comparison(rows(a), rows(b), key=("training seed", "scene")).counts()
    return {**test, "p": test["p"] if test["pairs"] else None}


def build_report(study: Study) -> dict:
    """The study's report from its cell files alone (flagging files of another recipe or code).

    In a chained study each training run's figures are its evaluation cells' episodes pooled, split by split,
    where every shard of the split is done: the same figures, intervals and pairs as one cell playing them all.
    """
    files = sorted((study.results / "cells").glob("*.json")) if (study.results / "cells").is_dir() else []
    by_file = {study.cell_file(c).name: c for c in study.units}
    loaded, flagged, states = [], [], {}
    for path in files:
        cell = by_file.get(path.name)
        state = study.status(cell) if cell is not None else None
        states[cell] = state
        if cell is None:
            flagged.append({"file": path.name, "why": "not a cell of this study's grid"})
        elif state.state == "flagged":
            flagged.append({"file": path.name, "why": state.why})
        elif state.state == "pending":
            why = study._chain_difference(cell, state.result) if study.chained else study.difference(cell, state.result)
            flagged.append({"file": path.name, "why": f"run from another recipe than the study's ({why})"})
        elif not study.chained:
            loaded.append(state.result)
    if study.chained:
        loaded = [r for run in study.cells if (r := _pooled_run(study, run, states)) is not None]
    # the code the cells ran: the version most of them share; the others are flagged, not pooled
    versions = Counter((r["code"].get("tree"), r["code"].get("dirty", False)) for r in loaded)
    reference = versions.most_common(1)[0][0] if versions else (None, False)
    kept = []
    for r in loaded:
        if (r["code"].get("tree"), r["code"].get("dirty", False)) != reference:
            flagged.append({"file": f"{r['cell']['name']}.json", "why": f"run at another code version (commit {r['code'].get('commit')})"})
        else:
            kept.append(r)
    if reference[1]:
        flagged.append({"file": "*", "why": "the pooled cells ran with uncommitted changes to the package"})
    order = {c.name: i for i, c in enumerate(study.cells)}
    kept.sort(key=lambda r: order[r["cell"]["name"]])
    cells = []
    for r in kept:
        row = {"cell": r["cell"]["name"], "regime": r["cell"]["regime"], "arm": r["cell"]["arm"], "seed": r["cell"]["seed"]}
        for split in SPLITS:
            if split in r["figures"]:
                f = r["figures"][split]
                row[split] = {"success": f["success"], "low": f["low"], "high": f["high"], "episodes": f["episodes"]}
        cells.append(row)
    pooled, paired = [], []
    for regime in study.spec.regimes:
        for arm in study.spec.arms:
            group = [r for r in kept if r["cell"]["regime"] == regime and r["cell"]["arm"] == arm]
            if group:
                entry = {"regime": regime, "arm": arm, "seeds": sorted(r["cell"]["seed"] for r in group)}
                for split in SPLITS:
                    rate = _pool(group, split)
                    if rate.episodes:
                        entry[split] = rate.as_dict()
                pooled.append(entry)
        if not study.compare:
            continue
        a_arm, b_arm = study.compare
        a = [r for r in kept if r["cell"]["regime"] == regime and r["cell"]["arm"] == a_arm]
        b = [r for r in kept if r["cell"]["regime"] == regime and r["cell"]["arm"] == b_arm]
        if a and b:
            seeds = sorted({r["cell"]["seed"] for r in a} & {r["cell"]["seed"] for r in b})
            paired.append({
                "regime": regime, "arms": [a_arm, b_arm], "seeds": seeds,
                **{split: _paired(a, b, split) for split in SPLITS},
                "per_seed": {str(s): _paired([r for r in a if r["cell"]["seed"] == s],
                                             [r for r in b if r["cell"]["seed"] == s], "test") for s in seeds},
            })
    if study.chained:  # the chain's cells not done; dropped: those the study names (a cell, or a whole run)
        left = [c for c in study.chain if (states.get(c) or study.status(c)).state != "done"]
        missing = [c.name for c in left if study.status(c).state != "dropped"]
        dropped = {name: why for name, why in study.spec.dropped.items()
                   if any(name in (c.name, c.run.name) for c in left)}
    else:
        missing = [c.name for c in study.cells if c.name not in {r["cell"]["name"] for r in kept}]
        dropped = {name: why for name, why in study.spec.dropped.items() if name in missing}
    return {"study": study.spec.study, "cells": cells, "pooled": pooled, "paired": paired, "flagged": flagged,
            "missing": [name for name in missing if name not in dropped], **({"dropped": dropped} if dropped else {}),
            "code": {"tree": reference[0]}}


def _pooled_run(study: Study, run: Cell, states: dict) -> dict | None:
    """A training run's result as an unchained cell's file would hold it, from its evaluation cells: per split
    whose every shard is done, their episodes in seed order (the order one cell plays them), their rate and
    Wilson interval; the code, the one they ran (``several`` where they differ). ``None``: no split done."""
    figures, codes = {}, []
    for split in SPLITS:
        shards = [c for c in study.chain if c.kind == "eval" and c.run == run and c.split == split]
        results = [states[c].result for c in shards if c in states and states[c].state == "done"]
        if not shards or len(results) < len(shards):
            continue
        episodes = sorted((e for r in results for e in r["figures"][split]["per_episode"]), key=lambda e: e[0])
        rate = SuccessRate.of(ok for _, ok in episodes)
        figures[split] = {"success": rate.rate, "low": rate.low, "high": rate.high, "episodes": rate.episodes,
                          "first_seed": episodes[0][0] if episodes else None, "per_episode": episodes}
        codes += [r["code"] for r in results]
    if not figures:
        return None
    versions = {(c.get("tree"), c.get("dirty", False)) for c in codes}
    code = codes[0] if len(versions) == 1 else {"commit": "several", "tree": "several", "dirty": True}
    return {"cell": {"regime": run.regime, "arm": run.arm, "seed": run.seed, "name": run.name},
            "figures": figures, "code": code}


def _rate(d: dict | None) -> str:
    if not d:
        return "-"
    return f"{100 * d['success'] if 'success' in d else 100 * d['rate']:.1f}% [{100 * d['low']:.1f}, {100 * d['high']:.1f}]"


def report_markdown(report: dict) -> str:
    """The report's tables: pooled per regime and arm, the paired tests, every cell, what was flagged."""
    parts = []
    rows = [{"regime": p["regime"], "arm": p["arm"], "training seeds": ",".join(map(str, p["seeds"])),
             "validation [95% CI]": _rate(p.get("validation")), "test [95% CI]": _rate(p.get("test")),
             "test episodes": p.get("test", {}).get("episodes", 0)} for p in report["pooled"]]
    parts.append("Pooled over training seeds (Wilson 95% intervals):\n\n" + (markdown_table(rows) if rows else "(no cells yet)"))
    if report["paired"]:
        rows = []
        for p in report["paired"]:
            t = p["test"]
            per_seed = "; ".join(f"s{s}: +{v['won']}/-{v['lost']}" for s, v in p["per_seed"].items())
            rows.append({"regime": p["regime"], "arms": " vs ".join(p["arms"]), "pairs": t["pairs"],
                         "won / lost": f"{t['won']} / {t['lost']}",
                         "exact McNemar p": "-" if t["p"] is None else f"{t['p']:.3g}", "per training seed": per_seed})
        parts.append("Paired on (training seed, test scene), first arm against the second:\n\n" + markdown_table(rows))
    if report["cells"]:
        rows = [{"cell": c["cell"], "validation": _rate(c.get("validation")), "test": _rate(c.get("test"))}
                for c in report["cells"]]
        parts.append("Every cell:\n\n" + markdown_table(rows))
    if report["flagged"]:
        parts.append("Flagged, left out of every figure above:\n\n" + "\n".join(
            f"- {f['file']}: {f['why']}" for f in report["flagged"]))
    if report["missing"]:
        parts.append(f"Not run yet ({len(report['missing'])}): " + ", ".join(report["missing"]))
    if report.get("dropped"):
        parts.append(f"Dropped, not to be run ({len(report['dropped'])}):\n\n" + "\n".join(
            f"- {name}: {why}" for name, why in report["dropped"].items()))
    return "\n\n".join(parts) + "\n"


def plot_report(study: Study, report: dict, path: Path) -> None:
    """Test success (validation, for a pilot) against the regime, one line per arm, with pooled Wilson intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    regimes = list(study.spec.regimes)
    split = "test" if any("test" in p for p in report["pooled"]) else "validation"  # a pilot has no test split
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(regimes), 3.2))
    for i, arm in enumerate(study.spec.arms):
        xs, ys, lo, hi = [], [], [], []
        for p in report["pooled"]:
            if p["arm"] == arm and split in p:
                x = regimes.index(p["regime"]) + (i - (len(study.spec.arms) - 1) / 2) * 0.08
                xs.append(x)
                ys.append(100 * p[split]["rate"])
                lo.append(100 * (p[split]["rate"] - p[split]["low"]))
                hi.append(100 * (p[split]["high"] - p[split]["rate"]))
        if xs:
            ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=arm)
    ax.set_xticks(range(len(regimes)), regimes)
    ax.set_ylim(0, 100)
    ax.set_ylabel(f"{split} success (%)")
    ax.set_title(study.spec.study)
    ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(study: Study) -> dict:
    """Build the report from the cell files and write ``report.json``, ``report.md``, ``success.png``.

    The study's ``README.md``, when it has the table markers, gets the tables between them.

    Raises:
        RecipeError: no cell is finished (every one pending, flagged or dropped): empty tables are
            never written over the ones there.
    """
    report = build_report(study)
    if not report["cells"]:
        said = Counter(study.status(c).state for c in study.units)
        raise RecipeError(f"{study.path}: no finished cell to report ({', '.join(f'{n} {k}' for k, n in said.items())}); "
                          f"the report and the README's tables are left as they are")
    study.results.mkdir(parents=True, exist_ok=True)
    write_atomic(study.results / "report.json", json.dumps(report, indent=1))
    table = report_markdown(report)
    write_atomic(study.results / "report.md", table)
    plot_report(study, report, study.results / "success.png")
    readme = study.results / "README.md"
    if readme.is_file():
        text = readme.read_text()
        if TABLE_START in text and TABLE_END in text:
            head, rest = text.split(TABLE_START, 1)
            _, tail = rest.split(TABLE_END, 1)
            write_atomic(readme, f"{head}{TABLE_START}\n{table}{TABLE_END}{tail}")
    return report


def seal_cells(study: Study) -> list[str]:
    """Write the digest of their figures into the grid's cell files that have none (``--seal``); the
    figures and every other field stay as they are. A file whose figures disagree with its own
    episodes is not sealed (it stays flagged). Returns the names of the cells sealed.
    """
    sealed = []
    for cell in study.units:
        path = study.cell_file(cell)
        state = study.status(cell)
        if state.result is not None and state.state != "flagged" and FIGURES_DIGEST not in state.result:
            write_atomic(path, json.dumps(seal(state.result), indent=1))
            sealed.append(cell.name)
    return sealed


def check_cells(study: Study) -> int:
    """``--cells`` / ``--check``: one line per cell (a chained study's, in the order they run, each pending one
    saying the cells it waits for); the number of cells pending, flagged or unsealed."""
    bad = 0
    for cell in study.units:
        state = study.status(cell)
        if isinstance(cell, ChainCell) and state.state == "pending" and state.result is None:
            waits = [d.name for d in study.depends(cell) if study.status(d).state != "done"]
            named = ", ".join(waits) if len(waits) <= 3 else f"{len(waits)} cells, {waits[0]} ... {waits[-1]}"
            state = CellState("pending", f"after {named}" if waits else "ready to run")
        print(state.line(cell.name))
        bad += state.state in ("pending", "flagged") or (state.state == "done" and FIGURES_DIGEST not in state.result)
    return bad


def main(argv: list[str]) -> int:
    """``worldagen study STUDY.yaml [--report] [--commit] [--jobs N | --backend ray] [--limit K] [--cells] [--check]
    [--seal]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="worldagen study", description=__doc__.split("\n\n")[0])
    parser.add_argument("study")
    parser.add_argument("--report", action="store_true", help="rebuild the report from the cell files and exit")
    parser.add_argument("--commit", action="store_true", help="git commit each cell file as it is written")
    parser.add_argument("--jobs", type=int, default=1, help="runner processes sharing the study (one core each)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local",
                        help="ray: each cell a Ray task on RAY_ADDRESS's cluster, else a local one (docs/ray.md)")
    parser.add_argument("--limit", type=int, default=None, help="stop after this many cells")
    parser.add_argument("--cells", action="store_true", help="list the cells and whether each is finished, and exit")
    parser.add_argument("--check", action="store_true",
                        help="--cells, exiting 1 where a cell is pending, flagged or unsealed (a study with no "
                             "results folder: nothing to check)")
    parser.add_argument("--seal", action="store_true",
                        help="write the digest of their figures into the cell files that have none, and exit")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        raise RecipeError(f"--jobs: expected a positive number, got {args.jobs}")
    study = Study(args.study)
    if args.seal:
        sealed = seal_cells(study)
        print(f"study: sealed {len(sealed)} cell files" + (f": {', '.join(sealed)}" if sealed else ""))
        return 0
    if args.check and not study.results.is_dir():
        print(f"study: {study.results}: no results folder, nothing to check")
        return 0
    if args.cells or args.check:
        bad = check_cells(study)
        if args.check and bad:
            print(f"study: {args.study}: {bad} of {len(study.units)} cells pending, flagged or unsealed", file=sys.stderr)
            return 1
        return 0
    if args.report:
        report = write_report(study)
        print(report_markdown(report))
        return 0
    if args.backend == "ray":
        if study.chained:
            raise RecipeError(f"{args.study}: --backend ray runs a study's grid cells whole; a chained study "
                              "(train_chunk, eval_shard_episodes) runs with --backend local (--jobs N)")
        if args.jobs > 1:
            raise RecipeError("--jobs: Ray runs as many cells at once as its cluster has CPUs for; "
                              "give --jobs with --backend local")
        report = run_study_on_ray(study, commit=args.commit, limit=args.limit)
        print(report_markdown(report))
        return 0
    if args.jobs > 1:
        rest = [*(["--commit"] if args.commit else []), *([f"--limit={args.limit}"] if args.limit else [])]
        code = run_jobs(args.study, args.jobs, rest)
        report = build_report(study)
        print(report_markdown(write_report(study) if report["cells"] else report))
        return code
    report = run_study(study, commit=args.commit, limit=args.limit)
    print(report_markdown(report))
    return 0


__all__ = ["CELL_READS", "FIGURES_DIGEST", "TRAIN_READS", "Cell", "CellState", "ChainCell", "Study", "StudyConfig",
           "build_report", "check_cells", "code_version", "figures_fault", "log_cell", "report_markdown", "run_cell",
           "run_chain_cell", "run_study", "run_study_on_ray", "seal", "seal_cells", "write_report"]
