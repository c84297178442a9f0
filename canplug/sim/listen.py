"""Which simulated devices hear a frame: by its exact id (route key), or,
for a device whose messages carry data in their id (a torque in a command's
id), by the id's other bits (a key and a key mask, as the host's masked
routing reads them). A model says its masked ids with ``listen_masks()``
beside ``listen_keys()``; one without it hears exact ids only."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Generic, TypeVar

__all__ = ["Listeners", "listen_masks"]

T = TypeVar("T")


def listen_masks(device: object) -> list[tuple[int, int]]:
    """A simulated device's ``listen_masks()`` (route key, key mask), or none."""
    masks = getattr(device, "listen_masks", None)
    return [] if masks is None else list(masks())


class Listeners(Generic[T]):
    """Route key -> who listens: exact keys first, then each key mask in the
    order it came (one dictionary look-up per mask)."""

    def __init__(self) -> None:
        self._exact: dict[int, list[T]] = {}
        self._masked: list[tuple[int, dict[int, list[T]]]] = []

    def add(self, key: int, who: T, mask: int | None = None) -> None:
        """``who`` hears ``key`` (with ``mask``: every key whose masked bits are ``key``'s)."""
        if mask is None:
            self._exact.setdefault(key, []).append(who)
            return
        for known, table in self._masked:
            if known == mask:
                break
        else:
            table = {}
            self._masked.append((mask, table))
        table.setdefault(key & mask, []).append(who)

    def get(self, key: int) -> list[T]:
        """Who hears a frame of route key ``key`` (each once, in the order added)."""
        found = self._exact.get(key, [])
        if not self._masked:
            return found
        out = list(found)
        for mask, table in self._masked:
            out.extend(w for w in table.get(key & mask, ()) if w not in out)
        return out

    def hears(self, key: int) -> bool:
        """Whether anyone hears ``key``."""
        return bool(self.get(key))

    @classmethod
    def of(cls, pairs: Iterable[tuple[T, Iterable[int], Iterable[tuple[int, int]]]]) -> Listeners[T]:
        """Listeners of (who, exact keys, (key, mask) pairs)."""
        out: Listeners[T] = cls()
        for who, keys, masks in pairs:
            for key in keys:
                out.add(key, who)
            for key, mask in masks:
                out.add(key, who, mask)
        return out
