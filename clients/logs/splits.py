"""Which split each imported episode goes to: the dataset format's index rule, or with a holdout
fraction F whole episodes held out as val and test, spread evenly over the log (numpy-free, so
the CLI's help can quote it).

The holdout rule, on the N episodes in time order (deterministic: it reads only N and F):
k = round(F * N) episodes go to val and k to test, at least 1 each when N >= 3 (and at most
N // 3, so train keeps a third). The log is cut into k blocks of consecutive episodes
(block b = episodes floor(b N / k) .. floor((b + 1) N / k) - 1); in a block of s episodes the one at
position floor(s / 3) is val and the one at floor(2 s / 3) test, the rest train. So each split's
stretches come from every part of the log (of the building it drove), val and test are distinct
episodes, and with equal-length episodes (``--episode-seconds``) about F of the log's time is in each.
"""

from __future__ import annotations

FORMAT_RULE = "index % 20 == 18 -> val, == 19 -> test, else train"
MIN_EPISODES = 3  # one train, one val, one test


def held_out(n: int, fraction: float) -> int:
    """k: how many episodes each of val and test gets."""
    if n < MIN_EPISODES or fraction <= 0:
        return 0
    return min(max(1, round(fraction * n)), n // MIN_EPISODES)


def holdout_splits(n: int, fraction: float) -> list[str]:
    """The split of each of ``n`` time-ordered episodes under the holdout rule."""
    k = held_out(n, fraction)
    splits = ["train"] * n
    for b in range(k):
        start, stop = b * n // k, (b + 1) * n // k
        size = stop - start
        splits[start + size // 3] = "val"
        splits[start + 2 * size // 3] = "test"
    return splits


def assign_splits(n: int, holdout: float | None) -> tuple[list[str], str]:
    """(the split of each of ``n`` time-ordered episodes, the rule used, in words)."""
    if holdout is None:
        from sim.dataset import split_of

        return [split_of(i) for i in range(n)], FORMAT_RULE
    if not 0 <= holdout < 0.5:
        raise ValueError(f"--holdout must be in [0, 0.5), got {holdout}")
    k = held_out(n, holdout)
    rule = (
        f"holdout {holdout}: of the {n} episodes in time order, k = {k} val and {k} test "
        f"(round({holdout} * {n}), at least 1 each from {MIN_EPISODES} episodes, at most n // {MIN_EPISODES}); "
        "k blocks of consecutive episodes, in a block of s the one at floor(s/3) -> val, floor(2s/3) -> test, "
        "else train"
    )
    return holdout_splits(n, holdout), rule
