"""One category vocabulary across sources: name normalisation and matching of a source's
categories onto the existing vocabulary.

The vocabulary key (``category_id``) is the normalized name of the first category that introduced
the entry. A source category joins an existing entry when its normalized name equals the entry's
name or one of the entry's synonyms, or when one of its synonyms equals an entry's name — so COCO
"dining table" and LVIS "dining_table" are one category, and LVIS "sofa" (synonym "couch") joins
COCO "couch" whichever of the two came first.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import pyarrow as pa

from datagen.store import Workspace
from schemas import CategorySourceRow, columns_to_table


def normalize_name(name: str) -> str:
    """Lowercase, '_' → ' ', whitespace collapsed and stripped."""
    return " ".join(str(name).replace("_", " ").lower().split())


@dataclass
class SourceCategory:
    """One category as a source file lists it."""

    source_category_id: str
    source_name: str
    synonyms: list[str] = field(default_factory=list)
    frequency: str | None = None


class Vocabulary:
    """The shared vocabulary as stored in ``category_sources``, plus what this ingest adds."""

    def __init__(self) -> None:
        self.names: set[str] = set()
        # synonym (normalized) -> vocabulary keys that list it; several only in odd vocabularies
        self.synonym_of: dict[str, set[str]] = {}
        self.known: dict[tuple[str, str], str] = {}

    @classmethod
    def load(cls, ws: Workspace) -> Vocabulary:
        vocab = cls()
        t = ws.read("category_sources")
        cols = t.select(["category_id", "name", "synonyms", "source", "source_category_id"]).to_pydict()
        for cid, name, syns, src, scid in zip(
            cols["category_id"],
            cols["name"],
            cols["synonyms"],
            cols["source"],
            cols["source_category_id"],
            strict=True,
        ):
            vocab.names.add(cid)
            vocab._add_synonyms(cid, [name, *(syns or [])])
            vocab.known[(src, scid)] = cid
        return vocab

    def _add_synonyms(self, cid: str, synonyms: Iterable[str]) -> None:
        for s in synonyms:
            if s and s != cid:
                self.synonym_of.setdefault(s, set()).add(cid)

    def match(self, name: str, synonyms: list[str]) -> str | None:
        """The existing vocabulary key for a (normalized) name and synonyms, or None."""
        if name in self.names:
            return name
        hits = self.synonym_of.get(name)
        if hits:
            return min(hits)
        for s in synonyms:
            if s in self.names:
                return s
        return None

    def resolve(self, source: str, cat: SourceCategory) -> tuple[str, bool]:
        """(category_id, whether this (source, source category) is new to the workspace)."""
        key = (source, cat.source_category_id)
        if key in self.known:
            # A category seen before keeps its mapping, so ids stay stable when the vocabulary grows.
            return self.known[key], False
        name = normalize_name(cat.source_name)
        syns = _normalized_synonyms(cat.synonyms, name)
        cid = self.match(name, syns) or name
        self.names.add(cid)
        self._add_synonyms(cid, [name, *syns])
        self.known[key] = cid
        return cid, True


def _normalized_synonyms(synonyms: Iterable[str], name: str) -> list[str]:
    out: list[str] = []
    for s in synonyms:
        n = normalize_name(s)
        if n and n != name and n not in out:
            out.append(n)
    return out


def category_rows(source: str, batch: str, new: list[tuple[str, SourceCategory]]) -> pa.Table:
    """CategorySourceRow table of the (category_id, source category) pairs new in this ingest."""
    cols: dict[str, list] = {name: [] for name in CategorySourceRow.model_fields}
    for cid, cat in new:
        name = normalize_name(cat.source_name)
        cols["category_id"].append(cid)
        cols["name"].append(name)
        cols["source"].append(source)
        cols["source_category_id"].append(cat.source_category_id)
        cols["source_name"].append(cat.source_name)
        cols["synonyms"].append(_normalized_synonyms(cat.synonyms, name))
        cols["frequency"].append(cat.frequency)
        cols["ingest_batch"].append(batch)
    return columns_to_table(CategorySourceRow, cols)
