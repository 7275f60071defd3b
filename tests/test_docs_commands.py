"""Every command the README and the docs pages give works as written: each ``ogm-*`` command and
each ``python -m MODULE`` runs with ``--help`` (exit code 0), and every flag the page passes it
is one its ``--help`` offers. A word after the command that is a subcommand of it (``ogm-bench
runtime``, ``ogm-prepare synth``, ``ogm-eval modes``) is checked as that subcommand's
``--help``. A shell script the page runs (``deploy/serve_behind_nginx.sh``) must be a tracked
file; the flags given to ``deploy/serve_behind_nginx.sh`` are ogm-serve's and are checked
against ``ogm-serve --help``. ``python FILE.py`` must name a tracked file. Other programs (curl,
docker, pip, git) are not ours and are not run. ``python -m torch.distributed.run ... -m MODULE``
is checked as ``MODULE`` (the launcher's own flags before it are torch's). A code line that is a
comment (``# at f850d1f (docs/EXPERIMENTS.md): python scripts/...``) names a command that runs at
that older commit, and is not run.

Commands are read from fenced and indented code blocks and from inline code spans (a span may
wrap across lines) of README.md and docs/**/*.md. Not docs/EXPERIMENTS.md: its commands run at
the old commits it names, not in this tree.
"""

from __future__ import annotations

import functools
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

BIN = Path(sys.executable).parent
PAGES = [REPO / "README.md"] + sorted(p for p in (REPO / "docs").rglob("*.md")
                                      if p.name != "EXPERIMENTS.md")
FLAG = re.compile(r"^(--?[A-Za-z][\w-]*)")
# Shell scripts whose arguments are ogm-serve's.
PASSES_TO = {"deploy/serve_behind_nginx.sh": "ogm-serve"}


def _blocks(text: str) -> list[str]:
    """Code lines of ``text``: fenced blocks, indented blocks (outside lists) and inline spans."""
    out, fenced = [], False
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        prev = lines[i - 1] if i else ""
        indented = line.startswith("    ") and (prev.strip() == "" or prev.startswith("    "))
        if fenced or indented:
            out.append(line.strip())
    prose = "\n".join(line for line in lines if not line.startswith("    "))
    out += [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", prose)]
    return out


def _join_continuations(lines: list[str]) -> list[str]:
    out: list[str] = []
    carry = ""
    for line in lines:
        if line.endswith("\\"):
            carry += line[:-1] + " "
            continue
        out.append(carry + line)
        carry = ""
    return out


def _words(part: str) -> list[str]:
    part = re.sub(r"(^|\s)#.*$", "", part).strip()     # a trailing comment
    try:
        words = shlex.split(part)
    except ValueError:                                 # an unbalanced quote in a placeholder
        words = part.split()
    while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):   # environment assignments
        words.pop(0)
    return words


def commands(page: Path) -> list[list[str]]:
    """The commands of ``page`` this test checks, as words."""
    found = []
    for line in _join_continuations(_blocks(page.read_text())):
        for part in re.split(r"&&|\|\||;|\|(?![^{]*})|&(?!\w)", line):
            words = _words(part)
            if not words:
                continue
            head = words[0]
            if head.startswith("ogm-") or head.endswith(".sh") or (
                    head in ("python", "python3") and len(words) > 1
                    and (words[1] == "-m" or words[1].endswith(".py"))):
                found.append(words)
    return found


@functools.lru_cache(maxsize=None)
def help_of(argv: tuple[str, ...]) -> tuple[int, str]:
    proc = subprocess.run([*argv, "--help"], capture_output=True, text=True, timeout=300,
                          cwd=REPO)
    return proc.returncode, proc.stdout + proc.stderr


def _program(words: list[str]) -> tuple[tuple[str, ...], list[str]]:
    """The program to ask for --help (with its subcommand, if any) and the words left."""
    if words[0] in ("python", "python3"):
        if words[1] == "-m":
            if words[2] == "torch.distributed.run" and "-m" in words[3:]:
                k = words.index("-m", 3)
                return (sys.executable, "-m", words[k + 1]), words[k + 2:]
            return (sys.executable, "-m", words[2]), words[3:]
        return (), words[2:]
    prog, rest = (str(BIN / words[0]),), words[1:]
    if rest and re.match(r"^[a-z][\w-]*$", rest[0]):
        rc, text = help_of((*prog, rest[0]))
        if rc == 0 and re.search(rf"usage: \S+ {re.escape(rest[0])}\b", text):
            return (*prog, rest[0]), rest[1:]
    return prog, rest


def _flags(words: list[str]) -> list[str]:
    out = []
    for w in words:
        m = FLAG.match(w.strip("[]()"))
        if m:
            out.append(m.group(1))
    return out


def _offered(flag: str, help_text: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", help_text) is not None


TRACKED = set(subprocess.run(["git", "ls-files"], capture_output=True, text=True, cwd=REPO,
                             check=True).stdout.split())


def problems(page: Path) -> list[str]:
    bad = []
    for words in commands(page):
        cmd = " ".join(words)
        if words[0].endswith(".sh"):
            if words[0] not in TRACKED:
                bad.append(f"{cmd}: {words[0]} is not a tracked file")
                continue
            if words[0] not in PASSES_TO:
                continue
            prog, rest = (str(BIN / PASSES_TO[words[0]]),), words[1:]
        elif words[0].startswith("python") and words[1].endswith(".py"):
            if words[1] not in TRACKED:
                bad.append(f"{cmd}: {words[1]} is not a tracked file")
            continue
        else:
            prog, rest = _program(words)
        rc, text = help_of(prog)
        if rc != 0:
            bad.append(f"{cmd}: {' '.join(Path(prog[0]).name if i == 0 else p for i, p in enumerate(prog))} "
                       f"--help exits {rc}: {text.strip().splitlines()[-1:]}")
            continue
        missing = [f for f in _flags(rest) if not _offered(f, text)]
        if missing:
            bad.append(f"{cmd}: not offered by its --help: {', '.join(missing)}")
    return bad


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_every_command_of_the_page_runs_and_takes_its_flags(page):
    bad = problems(page)
    assert not bad, f"{page.relative_to(REPO)}:\n" + "\n".join(bad)


def test_the_reader_finds_commands_in_every_form():
    page = REPO / "README.md"
    text = ("Run `ogm-bench stream --hz 20\n--passes 3` inline.\n\n    ogm-eval --data D \\\n"
            "        --baselines   # a comment\n\n```\nOGM_X=1 ogm-serve --port 1 && curl x\n```\n")
    found = [w for line in _join_continuations(_blocks(text)) for w in [line]]
    assert "ogm-bench stream --hz 20 --passes 3" in found
    assert any(line.startswith("ogm-eval --data D") and "--baselines" in line for line in found)
    assert commands(page)   # the README gives commands at all
    words = _words("OGM_X=1 ogm-serve --port 1 # note")
    assert words == ["ogm-serve", "--port", "1"]
    assert _flags(["[--streams", "8]", "--x=1", "DIR"]) == ["--streams", "--x"]
