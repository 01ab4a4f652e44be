"""Disjoint sets (union-find) over names: the connected parts of a graph, built edge by edge."""

from __future__ import annotations

from collections.abc import Iterable


class DisjointSets:
    """Groups of names that ``union`` joins; ``find`` gives a group's representative (path halving)."""

    def __init__(self, names: Iterable[str]) -> None:
        self.parent = {n: n for n in names}

    def __contains__(self, name: str) -> bool:
        return name in self.parent

    def find(self, name: str) -> str:
        """The representative of ``name``'s group."""
        parent = self.parent
        while parent[name] != name:
            parent[name] = parent[parent[name]]
            name = parent[name]
        return name

    def union(self, a: str, b: str) -> bool:
        """Join the groups of ``a`` and ``b`` (the smaller representative stays); False when already one."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[max(ra, rb)] = min(ra, rb)
        return True
