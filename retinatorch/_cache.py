"""Derived state that is never stale: values computed from tensors, rebuilt when a source changes.

A layer keeps what it derives from its buffers and parameters (PSFs, OTFs, sampling matrices, effective
kernels) in a :class:`DerivedCache`. Each entry remembers the source tensors it was built from (the objects
themselves, so an ``id`` cannot be reused while the entry lives) and their ``_version`` counters, which
every in-place operation bumps (``copy_`` in ``load_state_dict``, ``fill_``, an optimizer step). The entry
is used only while every source is the same object at the same version and the extra key (dtype, device,
image size, ...) is equal; otherwise it is rebuilt. ``Module.to()`` replaces the buffers, so entries are
rebuilt on the new device or dtype.

Nothing is cached where the value must carry a gradient (a source requires grad and grad mode is on): the
value is then computed each call. Under ``torch.compile`` the look-up runs eagerly (``torch.compiler.disable``,
a graph break), because Dynamo does not guard on ``_version``: a check traced into the graph would be frozen
there, and the graph would keep a value from before an in-place edit. Copies (``copy.deepcopy``,
``pickle``) start with an empty cache.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import Any, Callable

import torch

__all__ = ["DerivedCache"]


class DerivedCache:
    """A small cache of values derived from tensors (module docstring)."""

    __slots__ = ("_entries",)

    def __init__(self):
        self._entries: dict = {}

    # run eagerly under torch.compile (a graph break): Dynamo does not guard on ``_version``, so a check traced
    # into a graph would be frozen there; eagerly it runs on every call and the cached tensor enters the graph
    @torch.compiler.disable
    def get(
        self,
        name: str,
        sources: Sequence[torch.Tensor | None],
        build: Callable[[], Any],
        key: Hashable = (),
        *,
        values: Callable[[], Hashable] | None = None,
        relocate: Callable[[Any], Any] | None = None,
    ) -> Any:
        """The value ``build()`` for ``sources`` and ``key``, rebuilt when any source changed.

        Args:
            name: entry name.
            sources: the tensors the value derives from (``None`` entries allowed).
            build: computes the value from the current sources.
            key: anything else the value depends on (hashable; dtype, device, sizes).
            values: for an expensive value, a snapshot of what it depends on (hashable, e.g. the sources'
                numbers as a tuple). When the sources are new objects or were edited but their snapshot equals
                the entry's (``.to()`` to another device, an edit that writes the same numbers back), the entry
                is kept, passed through ``relocate`` (e.g. to the sources' new device), instead of rebuilt.
            relocate: see ``values`` (default: the value as it is).
        """
        if torch.is_grad_enabled() and any(s is not None and s.requires_grad for s in sources):
            return build()
        stamp = tuple((s, s._version) if s is not None else (None, None) for s in sources)
        entry = self._entries.get(name)
        if entry is not None and entry[1] == key:
            old_stamp = entry[0]
            if len(old_stamp) == len(stamp) and all(a is b and va == vb for (a, va), (b, vb) in zip(old_stamp, stamp)):
                return entry[2]
            if values is not None and entry[3] is not None:
                snapshot = values()
                if snapshot == entry[3]:
                    value = entry[2] if relocate is None else relocate(entry[2])
                    self._entries[name] = (stamp, key, value, snapshot)
                    return value
        snapshot = None if values is None else values()
        value = build()
        self._entries[name] = (stamp, key, value, snapshot)
        return value

    def clear(self) -> None:
        """Drop every entry (they are rebuilt on next use)."""
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)

    # copies start empty: entries are rebuilt from the copy's own tensors (and pickles stay small)
    def __reduce__(self):
        return (DerivedCache, ())

    def __deepcopy__(self, memo):
        return DerivedCache()
