"""Exploration plugs for the DreamerV3 backbone (supplementary §6.4, §9.2).

Each method is a :class:`agents.dreamer.streams.RewardStream`: it learns from replayed
real data in ``update`` and scores imagined latent transitions in ``reward``; the
backbone gives it its own critic and return normaliser.

- :class:`RND` — random network distillation on pixel observations, reward divided by
  its running standard deviation, distilled into a latent reward head for imagination.
- :class:`ICM` — forward and inverse models on the backbone's latent features (an
  inverse-dynamics embedding; MSE inverse loss for continuous actions).
- :class:`Plan2Explore` — an ensemble of one-step models of the next stochastic state
  from (deterministic state, stochastic state, action), evaluated as one batched
  computation; the reward is the ensemble's disagreement.
"""
from .icm import ICM
from .plan2explore import BatchedMLP, Plan2Explore
from .rnd import RND, RunningMeanStd

__all__ = ["RND", "RunningMeanStd", "ICM", "Plan2Explore", "BatchedMLP"]
