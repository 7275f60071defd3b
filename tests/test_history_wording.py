"""No tracked text file tells the project's development history in words a reader cannot look
up: no ordinal work periods (an ordinal before "session" or "round") and no tracker numbers
("issue" and a number, "#" and a number). A figure names its date or its commit instead. API
names such as ``SessionConfig`` or ``InferenceSession`` do not match: the pattern needs an
ordinal before "session", or a number after it. Each file is searched whole, so wording that a
line break splits ("the ninth" at a line's end, "session" on the next) is found too.

The pattern, case-insensitive:

* an ordinal word or ``\\d+(st|nd|rd|th)`` followed by ``session``, ``round`` or ``work period``;
* ``session`` or ``sessions`` followed by a number;
* ``issue`` or ``issues`` followed by a number (with or without ``#``);
* ``#`` and a number not preceded by a word character, ``/`` or ``&``: ``&#123;`` is an HTML
  entity and ``page/#12`` an anchor, neither a tracker number.

Only real false positives are exempt, each named: a hexadecimal colour (``#333``, ``#1f77b4``)
is ``#`` followed by 3, 4, 6 or 8 hexadecimal digits and may be all digits; it counts as a colour
where a CSS or colour context names it (``color``, ``colour``, ``fill``, ``stroke``,
``background``) on the same line.
"""

from __future__ import annotations

import re
import subprocess

from conftest import REPO

HISTORY = re.compile(
    r"(?i)\b(first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth"
    r"|thirteenth|fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth"
    r"|\d+(st|nd|rd|th))\s+(session|round|work period)\b"
    r"|\bsessions?\s+\d+\b"
    r"|\bissues?\s+#?\d+\b"
    r"|(?<![\w/&])#\d+\b")
COLOUR = re.compile(r"#(?:[0-9a-fA-F]{8}|[0-9a-fA-F]{6}|[0-9a-fA-F]{3,4})\b")
COLOUR_CONTEXT = re.compile(r"(?i)colou?r|fill|stroke|background")


def tracked_text_files() -> list[str]:
    names = subprocess.run(["git", "ls-files", "-z"], capture_output=True, cwd=REPO,
                           check=True).stdout.decode().split("\0")
    out = []
    for name in filter(None, names):
        path = REPO / name
        if not path.is_file():
            continue
        head = path.read_bytes()[:8192]
        if b"\0" in head:          # binary: images, weights, numpy arrays
            continue
        out.append(name)
    return out


def hits(text: str) -> list[tuple[int, str]]:
    """``(offset, wording)`` of every match in ``text``."""
    found = []
    for m in HISTORY.finditer(text):
        line = text[text.rfind("\n", 0, m.start()) + 1:text.find("\n", m.end()) % (len(text) + 1)]
        if m.group(0).startswith("#") and COLOUR_CONTEXT.search(line) and COLOUR.match(text, m.start()):
            continue
        found.append((m.start(), " ".join(m.group(0).split())))
    return found


def test_no_tracked_file_tells_development_history():
    bad = []
    for name in tracked_text_files():
        try:
            text = (REPO / name).read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for offset, wording in hits(text):
            n = text.count("\n", 0, offset) + 1
            bad.append(f"{name}:{n}: {wording!r}: {text.splitlines()[n - 1].strip()[:120]}")
    assert not bad, "development-history wording:\n" + "\n".join(bad)


def test_the_pattern_catches_history_and_spares_api_names_entities_and_colours():
    # Built from parts, so that this file does not match its own pattern.
    for ordinal, noun in (("the sixteenth", "session"), ("in the 3rd", "round"),
                          ("the eleventh", "work period")):
        assert hits(f"{ordinal} {noun}") and hits(f"{ordinal}\n{noun}"), ordinal
    for word, number in (("Session", "4"), ("sessions", "2-3"), ("issue", "16"),
                         ("Issues", "#" + "7"), ("the paper's", "#" + "12")):
        assert hits(f"{word} {number}"), word
    assert hits("(" + "#" + "5)")
    for text in ("SessionConfig(intra_op_threads=2)", "an InferenceSession per graph",
                 "a session of 4 streams", "&#123; and &#x7b;", "docs/page/#12",
                 "colors: ['#333', '#1f77b4']", "issue a request"):
        assert not hits(text), text
