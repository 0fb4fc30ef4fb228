"""Rendezvous (highest-random-weight) hashing of vessels over live workers (DESIGN 2).

Every worker computes the same owner from the same membership, with no coordination; when a
worker leaves, only its vessels move, each to the survivor that weighs highest for it.
"""

import hashlib


def weight(worker: str, vessel: str) -> int:
    return int.from_bytes(hashlib.blake2b(f"{worker}\x00{vessel}".encode(), digest_size=8).digest(), "big")


def owner(vessel: str, workers) -> str | None:
    return max(workers, key=lambda w: (weight(w, vessel), w), default=None)
