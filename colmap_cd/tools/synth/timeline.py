"""Changes that arrive over time: the street's queries split into batches in time, each change in
effect from some batch on, one undone later (``colmap-cd synth --batches N``).

Batch b (1-based) sees the changes in effect at b: ``active_at(b)``. Per block, half of its
changes (drawn) are there from the first batch, the others appear at batches drawn from 2 to
0.6 N; one change of the whole street that is there from the first batch is undone (the old
sign put back, the kiosk back in place) at batch N // 2 + 1, and the map is right about it again
from then on. The map was captured before every change (time 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colmap_cd.tools.synth.scene import Change


@dataclass
class Timeline:
    num_batches: int
    appears: dict  # change_id -> the first batch it is in effect
    undone: dict  # change_id -> the first batch it is no longer in effect

    def active_at(self, batch: int) -> frozenset:
        """The ids of the changes in effect at ``batch`` (1-based)."""
        return frozenset(c for c, first in self.appears.items()
                         if first <= batch and not (c in self.undone and self.undone[c] <= batch))

    def as_dict(self, changes: list[Change]) -> dict:
        return {"num_batches": self.num_batches,
                "changes": [{"change_id": c.change_id, "kind": c.kind, "description": c.description,
                             "x_m": c.x_m, "side": c.side, "appears_batch": self.appears[c.change_id],
                             "undone_batch": self.undone.get(c.change_id)} for c in changes]}


def make_timeline(changes: list[Change], num_batches: int, seed: int, per_block: int) -> Timeline:
    """A schedule for ``changes`` (``per_block`` consecutive ones per block) over ``num_batches``."""
    if num_batches < 2:
        raise ValueError(f"a timeline needs at least 2 batches, got {num_batches}")
    rng = np.random.default_rng([seed, 3])
    last_onset = max(2, round(0.6 * num_batches))
    appears = {}
    for start in range(0, len(changes), per_block):
        block = [c.change_id for c in changes[start:start + per_block]]
        order = rng.permutation(len(block))
        for rank, k in enumerate(order):
            early = rank < (len(block) + 1) // 2
            appears[block[k]] = 1 if early else int(rng.integers(2, last_onset + 1))
    first_ones = sorted(c for c, b in appears.items() if b == 1)
    undone = {int(rng.choice(first_ones)): num_batches // 2 + 1}
    return Timeline(num_batches, appears, undone)


def split_into_batches(count: int, num_batches: int, seed: int) -> np.ndarray:
    """(count,) the 1-based batch of each of ``count`` queries: drawn, in near-equal batches."""
    rng = np.random.default_rng([seed, 4])
    batch = np.empty(count, np.int64)
    for b, members in enumerate(np.array_split(rng.permutation(count), num_batches)):
        batch[members] = b + 1
    return batch
