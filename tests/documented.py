"""The `dynflowdrive` commands of a document's bash blocks, as the tests of the documented journeys run them."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def documented_commands(name: str) -> list[list[str]]:
    """The words after ``dynflowdrive`` of every line of docs/NAME's bash blocks that runs it (comments dropped,
    backslash continuations joined), in the order of the document."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", (DOCS / name).read_text(), re.S):
        for line in block.replace("\\\n", " ").splitlines():
            words = shlex.split(line, comments=True)
            if words[:1] == ["dynflowdrive"]:
                commands.append(words[1:])
    return commands


def shrunk(words: list[str], extra: dict[str, list[str]], values: dict[str, str] | None = None) -> list[str]:
    """A documented command as a test runs it: the words of ``extra[subcommand]``, its key=value words beside the
    command's own (argparse takes them in one run) and its flags at the end, and the value of each flag of
    ``values`` (``{"--modes": "4"}``) replaced."""
    words = list(words)
    for flag, value in (values or {}).items():
        words[words.index(flag) + 1] = value
    added = extra.get(words[0], [])
    overrides, flags = [w for w in added if not w.startswith("-")], [w for w in added if w.startswith("-")]
    own = [i for i, word in enumerate(words) if i and "=" in word and not word.startswith("-")]
    at = own[-1] + 1 if own else len(words)
    return [*words[:at], *overrides, *words[at:], *flags]
