"""The README and docs/ stay true: the README's size, its demo block against a real run of the demo,
docs/config.md against the key table, every `warpfiber ...` command line against the CLI's parser,
and every relative link against the files."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from warpfiber.cli import parser
from warpfiber.config import config_markdown, tomllib

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DEMO = "$ .venv/bin/warpfiber run configs/quick.toml"


def code_blocks(text: str, lang: bool = False) -> list:
    """The lines of every fenced code block of a Markdown text (with lang: (language, lines))."""
    blocks = [(k, b.splitlines()) for k, b in re.findall(r"^```([^\n]*)\n(.*?)^```", text, re.S | re.M)]
    return blocks if lang else [b for _, b in blocks]


def test_readme_is_at_most_10_kb():
    size = len(README.read_bytes())
    assert size <= 10 * 1024, f"README.md is {size} bytes; keep it a guide (details go to docs/)"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The README's first command's run, once: the demo on the CPU from a fresh bed cache, in a
    directory of its own (it writes quick.h5 there)."""
    work = tmp_path_factory.mktemp("demo")
    env = dict(os.environ, WARPFIBER_CACHE=str(work / "beds"))
    done = subprocess.run([sys.executable, "-m", "warpfiber.cli", "run", str(ROOT / "configs" / "quick.toml")],
                          cwd=work, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    return done


def test_readme_demo_block_is_what_the_demo_prints(demo):
    """The summary (stdout) is compared line by line; the progress lines shown (stderr) must each be
    a line the run printed, except those with the speed (steps/s), which vary run to run."""
    block = next(b for b in code_blocks(README.read_text()) if b and b[0] == DEMO)
    start = next(i for i, line in enumerate(block) if line.startswith("steady drag"))
    assert block[start:] == demo.stdout.splitlines(), "README's demo summary is stale: paste the demo's output"
    printed = set(demo.stderr.splitlines())
    for line in block[1:start]:
        if "steps/s" not in line:
            assert line in printed, f"README's demo block shows a line the demo did not print: {line!r}"


def test_readme_commands_match_ci():
    """The README starts with the demo command and the test command; .ci/run runs the latter."""
    first, second = (b[0] for b in code_blocks(README.read_text())[:2])
    assert first.split(" && ")[-1] == DEMO.removeprefix("$ "), "the demo block must show the first command's run"
    assert second in (ROOT / ".ci" / "run").read_text(), ".ci/run must run the README's test command"


def test_config_page_is_current():
    assert (ROOT / "docs" / "config.md").read_text() == config_markdown(), (
        "docs/config.md is stale: python -m warpfiber.config > docs/config.md")


def warpfiber_commands(text: str) -> list[str]:
    """Every `warpfiber ...` command line of a Markdown text: in bash code blocks, after a `$ ` prompt
    in other code blocks (the rest is output), in inline code; also after an `&&`."""
    lines = [line.removeprefix("$ ") for k, b in code_blocks(text, lang=True) for line in b
             if k == "bash" or line.startswith("$ ")]
    lines += re.findall(r"`([^`\n]+)`", re.sub(r"^```.*?^```", "", text, flags=re.S | re.M))
    found = []
    for line in lines:
        for part in line.split(" && "):
            part = part.split("  #")[0].strip()
            if re.match(r"(\.venv/bin/)?warpfiber ", part):
                found.append(part)
    return found


def sweep_out_dirs() -> set[str]:
    return {tomllib.loads(p.read_text())["sweep"]["out_dir"] for p in (ROOT / "configs" / "sweeps").glob("*.toml")}


PAGES = ["README.md"] + sorted(p.relative_to(ROOT).as_posix() for p in ROOT.glob("docs/**/*.md"))


@pytest.mark.parametrize("page", PAGES)
def test_commands_parse(page):
    """Each command names a subcommand and options that the CLI accepts (parsed, not run); a config
    it names exists, and `report` names directories that a sweep of configs/sweeps writes, or run
    files and directories of the repository (a shell pattern matching some), or the placeholder DIR."""
    commands = warpfiber_commands((ROOT / page).read_text())
    assert page != "README.md" or len(commands) >= 8
    for command in commands:
        argv = shlex.split(command)[1:]
        try:
            args = parser().parse_args(argv)
        except SystemExit:
            pytest.fail(f"{page}: command does not parse: {command}")
        for arg in argv:
            if arg.startswith("configs/"):
                assert (ROOT / arg).exists(), f"{command}: no {arg}"
        if args.command == "report":
            for src in args.sources:
                if not src.isupper():  # DIR: a placeholder
                    assert src in sweep_out_dirs() or list(ROOT.glob(src)), f"{command}: no sweep writes {src}"


@pytest.mark.parametrize("page", PAGES)
def test_relative_links_resolve(page):
    path = ROOT / page
    for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        file = (path.parent / target.split("#")[0]).resolve()
        assert file.exists(), f"{page}: link to {target}, which does not exist"
