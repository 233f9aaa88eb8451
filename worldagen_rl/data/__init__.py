"""Trajectory storage, dataset readers and writers, demo collection.

* :mod:`~worldagen_rl.data.store`: :class:`TrajectoryStore`, the on-disk store of
  memory-mapped episodes and its window replay buffer.
* :mod:`~worldagen_rl.data.collect`: :func:`collect_demos`, scripted experts rolled
  out into a store.
"""

from worldagen_rl.data.store import EpisodeStorage, StoreError, TrajectoryStore, flatten_rollout

__all__ = ["EpisodeStorage", "StoreError", "TrajectoryStore", "flatten_rollout"]
