"""Training pairs from traversals: the interval mixture, pair building, and the split by traversal."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

SPLITS = ("train", "val", "test")
SPLIT_FRACTIONS = (0.98, 0.01, 0.01)
#: Seed of :func:`fresh_pairs` in the tools that evaluate on them (a dataset's own pairs use its own seed).
FRESH_PAIRS_SEED = 104_729


@dataclass(frozen=True)
class IntervalMixture:
    """Gaussian mixture over the step interval between the two states of a pair, on the integers [low, high].

    The pmf is the mixture density at each integer, renormalised over [low, high] (a truncated mixture).
    Defaults: short, medium and long moves, as in the paper's 10-150-step interval distribution.
    """

    means: tuple[float, ...] = (25.0, 70.0, 120.0)
    stds: tuple[float, ...] = (10.0, 20.0, 20.0)
    weights: tuple[float, ...] = (0.4, 0.35, 0.25)
    low: int = 10
    high: int = 150

    def __post_init__(self) -> None:
        if not (len(self.means) == len(self.stds) == len(self.weights)) or not self.means:
            raise ValueError("means, stds and weights must have the same non-zero length")
        if min(self.stds) <= 0 or min(self.weights) < 0 or sum(self.weights) <= 0 or not 1 <= self.low < self.high:
            raise ValueError("stds > 0, weights >= 0 (not all 0) and 1 <= low < high are required")

    def pmf(self) -> tuple[np.ndarray, np.ndarray]:
        """``(intervals, probabilities)`` over low..high."""
        k = np.arange(self.low, self.high + 1, dtype=np.float64)
        density = sum(
            w / s * np.exp(-0.5 * ((k - m) / s) ** 2)
            for m, s, w in zip(self.means, self.stds, self.weights, strict=True)
        )
        return k.astype(np.int64), density / density.sum()

    def cdf(self) -> tuple[np.ndarray, np.ndarray]:
        """``(intervals, cumulative probabilities)`` over low..high, the last exactly 1 (``Generator.choice``'s
        mapping of a uniform draw: the first interval whose cumulative probability exceeds it)."""
        k, p = self.pmf()
        cdf = p.cumsum()
        return k, cdf / cdf[-1]

    def mean(self) -> float:
        k, p = self.pmf()
        return float(np.sum(k * p))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        k, p = self.pmf()
        return rng.choice(k, size=n, p=p)

    def to_dict(self) -> dict:
        return {key: list(v) if isinstance(v, tuple) else v for key, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> IntervalMixture:
        """The mixture of :meth:`to_dict` (e.g. a dataset manifest's ``mixture``)."""
        return cls(**{key: tuple(v) if isinstance(v, list) else v for key, v in data.items()})


def build_pairs(steps: int, mixture: IntervalMixture, rng: np.random.Generator, per_state: int = 1) -> np.ndarray:
    """Pairs of one traversal: every start step ``i`` draws an interval ``k``; kept when ``i + k < steps``.

    ``per_state > 1`` draws that many intervals for every start step and drops repeated pairs (the states are
    reused, so a round of traversals gives more pairs; ``per_state = 1`` is the dataset's rule).

    Returns ``(n_pairs, 2)`` int32 of (start step, goal step).
    """
    return build_pairs_many(steps, mixture, [rng], per_state)[0]


def build_pairs_many(
    steps: int, mixture: IntervalMixture, rngs: Sequence[np.random.Generator], per_state: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`build_pairs` of many traversals at once (traversal ``i`` draws from ``rngs[i]``): the same pairs as
    one call per traversal, concatenated in traversal order, with the pmf and the sampling vectorised.

    Returns ``(pairs, owner)``: ``(n_pairs, 2)`` int32 (start step, goal step) and ``(n_pairs,)`` int64, the
    traversal (index into ``rngs``) of each pair.
    """
    if int(per_state) < 1:
        raise ValueError(f"per_state must be >= 1, got {per_state}")
    per_state, n = int(per_state), steps * int(per_state)
    k, cdf = mixture.cdf()
    # the draws of Generator.choice(k, size=n, p=p): uniforms mapped through the cdf
    uniform = np.stack([rng.random(n) for rng in rngs]) if len(rngs) else np.zeros((0, n))
    goal = (k[cdf.searchsorted(uniform, side="right")] + np.repeat(np.arange(steps), per_state)).astype(np.int32)
    goal = goal.reshape(len(rngs), steps, per_state)
    if per_state > 1:  # each start's goals sorted (as np.unique sorts them), repeats dropped
        goal.sort(axis=2)
    keep = goal < steps
    if per_state > 1:
        keep[:, :, 1:] &= goal[:, :, 1:] != goal[:, :, :-1]
    pairs = np.empty((int(keep.sum()), 2), dtype=np.int32)
    pairs[:, 0] = np.broadcast_to(np.arange(steps, dtype=np.int32)[None, :, None], keep.shape)[keep]
    pairs[:, 1] = goal[keep]
    owner = np.repeat(np.arange(len(rngs), dtype=np.int64), keep.reshape(len(rngs), -1).sum(axis=1))
    return pairs, owner


def paired_traversals(split) -> np.ndarray:
    """Rows of the traversals of ``split`` (a ``SplitData``: ``q`` traversal after traversal, ``pairs`` into it)
    that own at least one of its pairs. A dataset cut at its pair count stores some traversals without any."""
    steps = len(split.q) // max(1, len(split.traversal_id))
    return np.unique(np.asarray(split.pairs[:, 0], dtype=np.int64) // max(1, steps))


def fresh_pairs(split, mixture: IntervalMixture, seed: int, per_state: int = 1) -> np.ndarray:
    """``(n, 2)`` int64 new pairs of ``split``'s states (a ``SplitData``), none of them one of its own pairs:
    drawn by the rule of :func:`build_pairs_many` from generators seeded ``(seed, traversal id)``, in the
    traversals that own pairs (:func:`paired_traversals`). For a model trained on ``split``, these are what a
    validation split by pair would hold: unseen pairs between states it trained on.

    Raises:
        ValueError: The split's traversals do not all have the same number of states.
    """
    n_states, n_traversals = len(split.q), len(split.traversal_id)
    if n_traversals == 0 or n_states % n_traversals:
        raise ValueError(f"{n_states} states do not split evenly into {n_traversals} traversals")
    steps = n_states // n_traversals
    rngs = [np.random.default_rng([seed, int(t)]) for t in split.traversal_id]
    local, owner = build_pairs_many(steps, mixture, rngs, per_state)
    pairs = local.astype(np.int64) + (owner * steps)[:, None]
    pairs = pairs[np.isin(owner, paired_traversals(split))]
    key = pairs[:, 0] * n_states + pairs[:, 1]
    own = np.asarray(split.pairs[:, 0], dtype=np.int64) * n_states + split.pairs[:, 1]
    return pairs[~np.isin(key, own)]


def round_pairs(uniform, steps: int, mixture: IntervalMixture):
    """The pairs rule of :func:`build_pairs_many` in torch, on the uniforms' device: ``uniform`` ``(n, steps,
    per_state)`` float64 in [0, 1) are the draws of ``n`` traversals (a round of ``n`` traversals run side by side).

    Returns ``(n_pairs, 2)`` int64 state indices ``step * n + traversal`` (start, goal) into the round's
    ``(steps, n)`` states, traversal after traversal as :func:`build_pairs_many` orders them. One device-to-host
    sync (the number of pairs kept).
    """
    import torch

    n, per_state = uniform.shape[0], uniform.shape[2]
    k, cdf = mixture.cdf()
    device = uniform.device
    cdf_t = torch.as_tensor(cdf, dtype=torch.float64, device=device)
    k_t = torch.as_tensor(k, dtype=torch.int64, device=device)
    start = torch.arange(steps, dtype=torch.int64, device=device)
    goal = k_t[torch.searchsorted(cdf_t, uniform, right=True)] + start[None, :, None]
    if per_state > 1:
        goal = goal.sort(dim=2).values
    keep = goal < steps
    if per_state > 1:
        keep[:, :, 1:] &= goal[:, :, 1:] != goal[:, :, :-1]
    row = torch.arange(n, dtype=torch.int64, device=device)[:, None, None]
    pairs = torch.stack([(start[None, :, None] * n + row).expand_as(goal), goal * n + row], dim=-1)
    return pairs[keep]


def expected_pairs_per_traversal(steps: int, mixture: IntervalMixture) -> float:
    """Mean number of pairs ``build_pairs`` gives for one traversal."""
    k, p = mixture.pmf()
    return float(np.sum(p * np.clip(steps - k, 0, None)))


def assign_splits(n_traversals: int, seed: int) -> np.ndarray:
    """Split code (0 train, 1 val, 2 test) of each traversal id: 98/1/1, at least one each from 3 traversals."""
    n_val = n_test = int(np.ceil(SPLIT_FRACTIONS[1] * n_traversals)) if n_traversals >= 3 else 0
    order = np.random.default_rng([seed, 0x5EED]).permutation(n_traversals)
    split = np.zeros(n_traversals, dtype=np.int8)
    split[order[:n_val]] = 1
    split[order[n_val : n_val + n_test]] = 2
    return split
