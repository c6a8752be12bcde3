"""Is a row of an ablation table distinguishable from the best one? A hierarchical bootstrap says.

A cell's number is the mean over seeds of one statistic per seed. For Meta-World that statistic is
the top-5 score: the mean of the five best success rates over the evaluations during training, each
a mean of 0/1 episode outcomes. The bootstrap redoes the whole computation on resampled data:
draw the seeds with replacement, then, within each drawn seed, the episodes with replacement;
recompute every evaluation's success rate, the top-5 per seed, and the mean over seeds.

Episode j of one run starts from the same initial state in every evaluation of that run, and in
every variant trained with the same seed (the evaluation seeds depend only on the run's seed), so:
- one draw of episode indices serves all evaluations of a seed (episodes are the sampled unit);
- rows that share their seeds share the draws (a paired bootstrap): their difference is not
  blurred by which initial states happened to be hard. Outcomes reconstructed from a success
  rate alone (eval.jsonl written before per-episode outcomes were stored) have no episode order,
  so their episodes are drawn privately.
Offline metrics (one number per seed) are bootstrapped over seeds only.

"Distinguishable from the best": the 95% percentile interval of best - row excludes 0. The
interval is centred on the observed difference (the top-5 score's replicates are biased up) and
widened by sqrt(S/(S-1)) for S seeds: resampling S units gives
(S-1)/S of the variance of their mean, which matters at the 2-3 seeds ablations run with. A
cell of one seed cannot be told from that seed's luck: it is tied with everything. Every draw
comes from a generator seeded from RNG_SEED and the data's shape, so a table prints the same
intervals every time.

Measured (benchmarks/significance.py; equal rows, 10 evaluations of 20 episodes, 300 tables): with
no seed-to-seed variation under 1% of equal pairs look different; with a seed-to-seed sd of 0.1
in success probability 15% (2 seeds), 10% (3) and 9% (5) do: when seeds truly differ, 2-5 seeds
pin that variation down poorly and the percentile interval stays optimistic.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

RNG_SEED = 9
RESAMPLES = 2000
LEVEL = 0.95
TOP = 5  # the paper's Meta-World score: the mean of the best five evaluations


@dataclass(frozen=True)
class SeedSample:
    """What one seed (one run) of a cell measured.

    outcomes: (evaluations, episodes). Per-episode 0/1 successes when `per_episode`, else one
    number per evaluation (shape (E, 1), e.g. an offline error). The seed's statistic is the mean
    of its `top` highest evaluation means (all of them when there are fewer).
    paired: the episode columns are in evaluation-seed order, comparable across rows.
    """

    seed: int
    outcomes: np.ndarray
    top: int = 1
    per_episode: bool = False
    paired: bool = False

    @property
    def episodes(self) -> int | None:
        return int(self.outcomes.shape[1]) if self.per_episode else None

    @property
    def evaluations(self) -> int:
        return int(self.outcomes.shape[0])

    def statistic(self) -> float:
        return float(_top_mean(self.outcomes.mean(axis=1, keepdims=True), self.top)[0])


def value_sample(seed: int, value: float) -> SeedSample:
    """A seed known only by its number: resampled at the seed level only."""
    return SeedSample(seed, np.array([[float(value)]]))


def episode_sample(seed: int, evaluations: list[list[int]], paired: bool = True) -> SeedSample:
    """A Meta-World run: the 0/1 outcome of every episode of every evaluation, scored top-5."""
    return SeedSample(seed, np.asarray(evaluations, dtype=np.float64), top=TOP, per_episode=True, paired=paired)


def _top_mean(rates: np.ndarray, top: int) -> np.ndarray:
    """rates (E, B) -> (B,): the mean of the `top` highest of the E rates."""
    k = min(top, rates.shape[0])
    return np.sort(rates, axis=0)[-k:].mean(axis=0)


def _rng(*key: int) -> np.random.Generator:
    return np.random.default_rng([RNG_SEED, *key])


def private_key(*names: str) -> int:
    """A stable integer for a (row, column): the stream of draws nothing else shares."""
    return zlib.crc32("\x00".join(names).encode())


def testable(samples: list[SeedSample]) -> bool:
    """Two seeds at least: one seed's luck cannot be told from a difference between variants."""
    return len(samples) >= 2


def replicates(samples: list[SeedSample], private: int, resamples: int = RESAMPLES) -> np.ndarray:
    """(resamples,) bootstrap replicates of the cell's number (the mean over seeds of each seed's statistic)."""
    samples = sorted(samples, key=lambda s: s.seed)
    n_seeds = len(samples)
    seed_ids = [s.seed for s in samples]
    # slot j of resample b holds seed slots[j, b]; the same seed set draws the same slots (paired)
    slots = _rng(1, n_seeds, *seed_ids).integers(0, n_seeds, size=(n_seeds, resamples))
    total = np.zeros(resamples)
    for j in range(n_seeds):
        for i, sample in enumerate(samples):
            chosen = slots[j] == i
            if chosen.any():
                total[chosen] += _seed_replicates(sample, j, private, chosen)
    return total / n_seeds


def _seed_replicates(sample: SeedSample, slot: int, private: int, chosen: np.ndarray) -> np.ndarray:
    """The seed's statistic in the resamples where `chosen` puts it in this slot."""
    x = sample.outcomes
    n = x.shape[1]
    if not sample.per_episode or n < 2:
        return np.full(int(chosen.sum()), sample.statistic())
    key = (2, slot, sample.seed, n) if sample.paired else (3, private, slot, sample.seed, n)
    # drawn for every resample, used where chosen: the draws stay the same whichever rows share them
    episodes = _rng(*key).integers(0, n, size=(len(chosen), n))[chosen]
    rates = x[:, episodes].mean(axis=2)   # (E, chosen): every evaluation, the same episodes
    return _top_mean(rates, sample.top)


@dataclass(frozen=True)
class Difference:
    """best - row: its bootstrap interval, and whether the row is tied with the best."""

    low: float | None     # None: not testable
    high: float | None
    tied: bool


def difference(best: np.ndarray | None, row: np.ndarray | None, observed: float, seeds: int,
               level: float = LEVEL) -> Difference:
    """From the replicates of the best cell and of a row (None: that side cannot be resampled).

    `observed`: best - row as the table prints it; `seeds`: the fewer seeds of the two cells.
    """
    if best is None or row is None or seeds < 2:
        return Difference(None, None, True)
    low, high = centred_interval(best - row, observed, seeds, level)
    return Difference(low, high, bool(low <= 0.0 <= high))


def centred_interval(diff: np.ndarray, observed: float, seeds: int, level: float = LEVEL) -> tuple[float, float]:
    """The `level` interval of a difference from its bootstrap replicates `diff`, about `observed`.

    Widened by sqrt(S/(S-1)) for S >= 2 seeds; with one seed the replicates resampled episodes
    only, and the interval (not widened) says nothing of the noise between training seeds.
    """
    # about the observed difference: a top-5 score's replicates run high (a resampled evaluation
    # spreads more, and the best five pick the spread up), and rows unlike each other unequally
    spread = np.quantile(diff, [(1 - level) / 2, (1 + level) / 2]) - diff.mean()
    low, high = observed + (np.sqrt(seeds / (seeds - 1)) if seeds >= 2 else 1.0) * spread
    return float(low), float(high)
