"""Seeds derived from several integers (a run seed and an epoch, a window id, a stamp ...), one rule for the
project: draws keyed this way do not depend on batch sizes, ranks or which other items were processed."""

from __future__ import annotations

import hashlib

import numpy as np


def mix_seed(*vals: int) -> int:
    """A 63-bit seed from integers (blake2b of their int64 bytes): different tuples give unrelated streams."""
    h = hashlib.blake2b(np.asarray(vals, np.int64).tobytes(), digest_size=8).digest()
    return int.from_bytes(h, "little") & ((1 << 63) - 1)
