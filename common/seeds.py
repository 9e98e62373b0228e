"""Seed derivation: one explicit seed per run, independent streams for each random part."""
from __future__ import annotations

import numpy as np


def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent seeds from one (the lockstep and the processes use the same)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


# the streams one run's seed (``sim.seed``) splits into, in order (the lockstep and the processes agree)
RUN_STREAMS = ("master_noise", "slave_noise", "master_nonce", "slave_nonce")


def noise_seed(seed: int, side: str) -> int:
    """The seed of ``side``'s measurement noise (Y = chi + n, (9))."""
    return derive_seeds(seed, len(RUN_STREAMS))[RUN_STREAMS.index(f"{side}_noise")]
