"""Versioned prompt files shipped in the package: ``<name>.v<N>.txt``.

``load(name)`` returns the newest version's text and its version label (``"v1"``);
``load("vlm_score.v1")`` pins one version. The version is stored with every reply (``prompt_version``
columns), so a changed prompt is a new file, never an edit of an old one: rows made with the old
text stay attributable, and the cache key (the full request) changes with the text.
"""

from __future__ import annotations

import re
from functools import cache
from importlib import resources

_FILE = re.compile(r"^(?P<name>[a-z0-9_]+)\.(?P<version>v\d+)\.txt$")


def available() -> dict[str, list[str]]:
    """name -> its versions, oldest first."""
    out: dict[str, list[str]] = {}
    for entry in resources.files(__name__).iterdir():
        m = _FILE.match(entry.name)
        if m:
            out.setdefault(m["name"], []).append(m["version"])
    return {k: sorted(v, key=lambda s: int(s[1:])) for k, v in sorted(out.items())}


@cache
def load(name: str) -> tuple[str, str]:
    """(text, version) of prompt ``name`` (newest version) or ``name.vN`` (that version).

    Raises KeyError naming the known prompts when there is no such file."""
    base, _, pinned = name.partition(".")
    versions = available().get(base, [])
    version = pinned or (versions[-1] if versions else "")
    if not version or version not in versions:
        known = ", ".join(f"{k} ({', '.join(v)})" for k, v in available().items())
        raise KeyError(f"no prompt file {name!r} in datagen/prompts; known: {known or '(none)'}")
    text = resources.files(__name__).joinpath(f"{base}.{version}.txt").read_text(encoding="utf-8")
    return text.strip() + "\n", version
