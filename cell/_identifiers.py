"""What makes a job order id canonical: NFC, and letters of one script (or one of the mixes a
single writing system uses), so two ids that look alike are the same text.

"MES-1" in NFD or with a Cyrillic "M" (U+041C) would otherwise be a second job beside "MES-1"
that an operator cannot tell apart. The mixes allowed are those of Unicode's "highly
restrictive" profile (UTS #39 §5.2): Latin with Han and Hiragana/Katakana (Japanese), with Han
and Bopomofo (Chinese) or with Han and Hangul (Korean). Digits, punctuation and symbols belong to
every script; a digit of another script (Arabic-Indic three, U+0663) counts as that script.

The jobs service refuses an id that breaks these rules whoever sends it; the MES gateway first
normalises what an MES sends to NFC (an MES cannot be expected to), then the same rules apply.
"""

from __future__ import annotations

import unicodedata

_ALLOWED_MIXES = (
    frozenset({"LATIN", "HAN", "HIRAGANA", "KATAKANA"}),
    frozenset({"LATIN", "HAN", "BOPOMOFO"}),
    frozenset({"LATIN", "HAN", "HANGUL"}),
)
# Letters whose name does not start with their script.
_NAME_PREFIXES = {
    "CJK": "HAN",
    "KATAKANA-HIRAGANA": "KATAKANA",
    "HALFWIDTH": "",  # HALFWIDTH KATAKANA LETTER ..., HALFWIDTH HANGUL ...: the next word
    "FULLWIDTH": "FULLWIDTH",  # fullwidth "MES" is not "MES": a script of its own
}


def script_of(char: str) -> str:
    """The script of a letter or digit ("LATIN", "CYRILLIC", "HAN", ...); "" for characters
    every script uses (ASCII digits, punctuation, symbols, marks)."""
    if char.isascii():
        return "LATIN" if char.isalpha() else ""
    category = unicodedata.category(char)
    if category[0] not in "LN":
        return ""
    words = unicodedata.name(char, "").split()
    if not words:
        return "UNKNOWN"
    first = words[0]
    if first in _NAME_PREFIXES:
        mapped = _NAME_PREFIXES[first]
        if mapped == "" and len(words) > 1:
            return _NAME_PREFIXES.get(words[1], words[1])
        return mapped or first
    return first


def identifier_problem(text: str) -> str:
    """Why `text` is not a canonical id ("" when it is): not NFC, or scripts mixed."""
    if not unicodedata.is_normalized("NFC", text):
        return "is not in Unicode normal form NFC"
    scripts = {script_of(char) for char in text} - {""}
    if len(scripts) <= 1 or any(scripts <= mix for mix in _ALLOWED_MIXES):
        return ""
    return "mixes scripts (" + ", ".join(sorted(s.lower() for s in scripts)) + "): look-alikes"
