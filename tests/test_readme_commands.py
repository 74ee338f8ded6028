"""Every `ys3am-edge` command line shown in the README files and docs/ parses with today's CLI: a renamed or
removed option shows up here, not on a harvester crew's terminal."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from ys3am_edge.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = ["README.md", "models/README.md"] + sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))


def shown_commands(text: str) -> list[str]:
    """`ys3am-edge ...` lines of the fenced code blocks, continuations joined, comments cut off."""
    out = []
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip().removeprefix("$ ")
            if not line.startswith("ys3am-edge "):
                continue
            line = re.split(r"\s+#", line)[0]
            out.append(line)
    return out


COMMANDS = [(doc, cmd) for doc in DOCS for cmd in shown_commands((ROOT / doc).read_text())]


def test_the_readmes_show_commands():
    assert sum(doc == "README.md" for doc, _ in COMMANDS) > 20


@pytest.mark.parametrize("doc,cmd", COMMANDS, ids=[f"{d}:{c[11:50]}" for d, c in COMMANDS])
def test_a_shown_command_parses(doc, cmd):
    # a synopsis line: its [optional parts] left out, its placeholders (N, DIR, FILE) given a value
    while re.search(r"\[[^\[\]]*\]", cmd):
        cmd = re.sub(r"\s*\[[^\[\]]*\]", "", cmd)
    cmd = re.split(r"\s\||\s>|\s&&|\s2>", cmd)[0]  # what follows a pipe or a redirection is another program's
    words = [re.sub(r"\$\{?\w+\}?", "x", w) for w in shlex.split(cmd)[1:]]
    words = ["1" if re.fullmatch(r"[A-Z][A-Z0-9_]*", w) else w for w in words]
    try:
        build_parser().parse_args(words)
    except SystemExit as err:
        pytest.fail(f"{doc}: `{cmd}` does not parse ({err})")
