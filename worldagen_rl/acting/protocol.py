"""Where a task's episodes start: a benchmark's official initial states on test, seeded draws elsewhere.

Most envs draw every episode's scene from its seed. A benchmark that fixes
its test scenes (LIBERO: 50 initial states per task, :attr:`EnvInfo.official_states
<worldagen_rl.envs.registry.EnvInfo.official_states>`) is evaluated as it is
published: the **test** split plays those states in order (``eval.init_states``
names a subset for cheaper runs), each bound to one test seed, so that episode
rows pair by seed as everywhere else and say which state they played; the
**validation** split (and every other act: TTT, detection, a custom
``eval.seed``) plays seeded draws of the benchmark's own placement sampler,
which are never an official state. Demonstrations are seeded draws too, from
seeds disjoint from both splits (:func:`worldagen_rl.recipe.validate`).

Examples:
    >>> from worldagen_rl.recipe import load_recipe
    >>> cfg = load_recipe(None, ["eval.split=test", "eval.init_states=[4, 9]"])
    >>> starts = episode_starts(cfg.eval, "libero/libero_object/2", first=502000)
    >>> starts.seeds, starts.env_kwargs
    ([502000, 502001], {'init_state_mode': 'seeded', 'seed_states': {502000: 4, 502001: 9}})
    >>> episode_starts(load_recipe(None).eval, "libero/libero_object/2", first=102000).env_kwargs
    {'init_state_mode': 'placement'}
    >>> episode_starts(cfg.eval, "robosuite/Lift", first=500000).env_kwargs
    {}
"""

from __future__ import annotations

from dataclasses import dataclass, field


from worldagen_rl.envs import env_info
from worldagen_rl.envs.registry import start_kwargs
from worldagen_rl.errors import RecipeError
from worldagen_rl.recipe import EvalConfig

__all__ = ["EpisodeStarts", "episode_starts"]


@dataclass
class EpisodeStarts:
    """The seeds of one task's episodes and how its env starts them.

    Attributes:
        seeds: the episodes' seeds, consecutive from the split's first.
        env_kwargs: more keyword arguments of ``make_env`` (:func:`~worldagen_rl.envs.registry.start_kwargs`).
        init_states: the official initial state of each episode, ``None`` for drawn scenes.
    """

    seeds: list[int]
    env_kwargs: dict = field(default_factory=dict)
    init_states: list[int] | None = None

    def state_of(self, seed: int | None) -> int | None:
        """The official initial state the episode of ``seed`` played (``None``: a drawn scene)."""
        if self.init_states is None or seed is None:
            return None
        return dict(zip(self.seeds, self.init_states)).get(int(seed))


def episode_starts(eval_cfg: EvalConfig, task: str, first: int, episodes: int | None = None) -> EpisodeStarts:
    """How ``task``'s evaluation episodes start from the split's ``first`` seed, as the recipe's ``eval`` group says.

    On the test split of a benchmark with official states: those named by
    ``eval.init_states`` (default: the first ``episodes``), one per seed; elsewhere
    ``episodes`` (default ``eval.episodes``) seeded scenes.

    Raises:
        RecipeError: ``eval.init_states`` names a state the benchmark does not
            have, or more episodes are asked of the test split than it has states.
    """
    episodes = episodes or eval_cfg.episodes
    official = env_info(task).official_states
    if not official or eval_cfg.split != "test" or eval_cfg.seed is not None:
        return EpisodeStarts(list(range(first, first + episodes)), start_kwargs(task))
    states = list(eval_cfg.init_states) or list(range(episodes))
    if max(states) >= official:
        hint = f"eval.episodes={episodes}" if not eval_cfg.init_states else f"eval.init_states={states}"
        raise RecipeError(f"recipe: {hint}: {task}'s benchmark fixes {official} initial states for testing "
                          f"(0..{official - 1}); name a subset with eval.init_states")
    seeds = list(range(first, first + len(states)))
    return EpisodeStarts(seeds, start_kwargs(task, dict(zip(seeds, states))), states)
