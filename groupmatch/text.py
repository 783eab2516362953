"""Wording shared by messages: counted nouns in the singular or the plural."""

from __future__ import annotations


def plural(count: int, noun: str, nouns: str | None = None) -> str:
    """``1 image``, ``2 images`` (``nouns``: the plural when it is not ``noun + "s"``)."""
    return f"{count} {noun if count == 1 else nouns or noun + 's'}"


def of_total(part: int, total: int, noun: str, nouns: str | None = None) -> str:
    """``1/1 image``, ``1/2 images``: the noun agrees with the total."""
    return f"{part}/{plural(total, noun, nouns)}"
