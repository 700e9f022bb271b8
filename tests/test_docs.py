"""The docs check: README.md stays a short user guide whose commands run, links resolve, and no dated notes
creep into the code or the reference docs.

- every ``quadrace ...`` command in a README shell block parses against the CLI (click's own parser, so an
  unknown option, subcommand or choice fails); every ``make TARGET`` names a Makefile target;
- every relative link (and its ``#anchor``) in README.md and docs/ resolves;
- README.md is at most 1,500 words;
- no text file under quadrace/, acmpc/, hil/, quadrace_cli/, cli.py, configs/, assets/ or docs/ holds a calendar date
  (YYYY-MM-DD): results name their commit and machine, git keeps the history (raw records in docs/results_data/
  keep theirs as data).
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import click
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"

README_MAX_WORDS = 1500
SHELL_LANGS = {"bash", "sh", "shell", "console", "zsh"}
DATE = re.compile(r"\b(19|20)\d\d-(0[1-9]|1[0-2])-(0[1-9]|[12]\d|3[01])\b")
DATED_TREES = ("quadrace", "acmpc", "hil", "quadrace_cli", "cli.py", "docs", "configs", "assets")
TEXT_SUFFIXES = {".py", ".md", ".yaml", ".yml", ".txt", ".toml", ".cfg", ".cpp", ".h", ".hpp", ".sh", ""}
# Raw result records: the date a measurement was taken is one of their data fields (docs/results.md cites them).
RAW_RECORDS = "docs/results_data/"
# Files another maintainer owns; the date check skips them until they are brought in line.
OWNED_ELSEWHERE: set[str] = set()


def _markdown_files() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def _shell_blocks(text: str) -> list[str]:
    blocks, lang, lines = [], None, []
    for line in text.splitlines():
        fence = re.match(r"^\s*```\s*([\w+-]*)", line)
        if fence and lang is None:
            lang, lines = (fence.group(1) or "").lower(), []
        elif fence:
            if lang in SHELL_LANGS:
                blocks.append("\n".join(lines))
            lang = None
        elif lang is not None:
            lines.append(line)
    return blocks


def _commands(block: str) -> list[list[str]]:
    """Shell words of each simple command in a block (continuations joined, comments and prompts dropped,
    split at ``&&``, ``||``, ``;`` and ``|``, leading ``VAR=value`` assignments removed)."""
    out = []
    for line in block.replace("\\\n", " ").splitlines():
        line = re.sub(r"^\s*\$\s+", "", line)
        lex = shlex.shlex(line, posix=True, punctuation_chars=";&|")
        lex.whitespace_split, lex.commenters = True, "#"
        words: list[str] = []
        for tok in [*lex, ";"]:
            if tok and set(tok) <= set(";&|"):
                while words and re.match(r"^[A-Za-z_][A-Za-z0-9_]*=", words[0]):
                    words.pop(0)
                if words:
                    out.append(words)
                words = []
            else:
                words.append(tok)
    return out


def _readme_commands() -> list[list[str]]:
    return [c for block in _shell_blocks(README.read_text()) for c in _commands(block)]


def _parse_cli(args: list[str]) -> None:
    """Parse ``quadrace ARGS`` the way the command would, down to the leaf command, without running it."""
    from cli import main

    cmd, name, parent, rest = main, "quadrace", None, list(args)
    while True:
        try:
            ctx = cmd.make_context(name, rest, parent=parent)
        except click.exceptions.Exit:  # --help / --version
            return
        if not isinstance(cmd, click.Group):
            return
        protected = ctx.__dict__.get("_protected_args", ctx.__dict__.get("protected_args", []))
        rest = [*protected, *ctx.args]
        if not rest:
            return
        name, cmd, rest = cmd.resolve_command(ctx, rest)
        parent = ctx


def test_readme_is_at_most_1500_words():
    words = len(README.read_text().split())
    assert words <= README_MAX_WORDS, f"README.md has {words} words (at most {README_MAX_WORDS})"


def test_readme_shows_make_train_and_make_test():
    # .ci/run runs `make test`: the README's test command is the one CI runs
    shown = [" ".join(c) for c in _readme_commands()]
    assert "make train" in shown and "make test" in shown, shown


def test_every_make_target_in_the_readme_exists():
    targets = set(re.findall(r"^([\w.-]+):", (ROOT / "Makefile").read_text(), re.MULTILINE))
    for words in _readme_commands():
        if words[0] == "make":
            for target in (w for w in words[1:] if "=" not in w and not w.startswith("-")):
                assert target in targets, f"`make {target}` is not a Makefile target"


def test_every_quadrace_command_in_the_readme_parses():
    commands = [c for c in _readme_commands() if Path(c[0]).name == "quadrace"]
    assert len(commands) >= 5, commands  # the first-hour path shows train, eval, replay and fly
    bad = []
    for words in commands:
        try:
            _parse_cli(words[1:])
        except click.UsageError as err:
            bad.append(f"{' '.join(words)}: {err.format_message()}")
    assert not bad, "\n".join(bad)


def test_the_command_check_catches_an_unknown_option():
    with pytest.raises(click.UsageError):
        _parse_cli(["train", "--no-such-option", "1"])
    with pytest.raises(click.UsageError):
        _parse_cli(["no-such-command"])
    _parse_cli(["eval", "runs/x", "--episodes", "64"])


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    in_code = False
    for line in path.read_text().splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
        m = re.match(r"^(#{1,6})\s+(.*?)\s*#*\s*$", line)
        if m and not in_code:
            slug = _slug(m.group(2))
            n = seen.get(slug, 0)
            out.add(slug if n == 0 else f"{slug}-{n}")
            seen[slug] = n + 1
    return out


def test_every_relative_link_resolves():
    bad = []
    for md in _markdown_files():
        text = re.sub(r"```.*?```", "", md.read_text(), flags=re.DOTALL)
        for target in re.findall(r"\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", text):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            dest = (md.parent / file_part).resolve() if file_part else md
            rel = md.relative_to(ROOT)
            if not dest.exists():
                bad.append(f"{rel}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
                bad.append(f"{rel}: {target} (no such heading)")
    assert not bad, "\n".join(bad)


def _dated_tree_files():
    for top in DATED_TREES:
        path = ROOT / top
        for f in [path] if path.is_file() else sorted(path.rglob("*")):
            rel = f.relative_to(ROOT).as_posix()
            if (f.is_file() and f.suffix in TEXT_SUFFIXES and "__pycache__" not in rel
                    and not rel.startswith(RAW_RECORDS) and rel not in OWNED_ELSEWHERE):
                yield rel, f


def test_no_calendar_dates_in_code_help_or_docs():
    bad = []
    for rel, f in _dated_tree_files():
        for no, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            if DATE.search(line):
                bad.append(f"{rel}:{no}: {line.strip()[:120]}")
    assert not bad, "calendar dates (put history in git or CHANGELOG.md):\n" + "\n".join(bad)


def test_no_dates_in_raw_record_names():
    # the docs cite these files by name
    named = [p.name for p in (ROOT / RAW_RECORDS).glob("*") if DATE.search(p.name)]
    assert not named, named
