"""The README as a manual: short, its links resolve, and what it states matches the code."""

import re
from pathlib import Path

import pytest

from marl_lookahead import runs
from marl_lookahead.cli import build_parser
from marl_lookahead.demo import MINUTES

ROOT = Path(__file__).parent.parent
README = (ROOT / "README.md").read_text()


def test_readme_is_at_most_250_lines():
    assert len(README.splitlines()) <= 250


@pytest.mark.parametrize("page", ["README.md", *sorted(p.name for p in (ROOT / "docs").glob("*.md"))])
def test_relative_links_resolve(page):
    path = ROOT / page if page == "README.md" else ROOT / "docs" / page
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", path.read_text())
    local = [link for link in links if not link.startswith("http")]
    assert [link for link in local if not (path.parent / link).exists()] == []


def test_demo_times_match_the_command_line_help(capsys):
    full, quick = MINUTES["full"], MINUTES["quick"]
    assert f"runs the main job (~{full} min on 2 idle cores)" in README
    assert f"(~{full} min; --quick ~{quick} min, 2 idle cores)" in README
    for argv in (["--help"], ["demo", "--help"]):
        with pytest.raises(SystemExit):
            build_parser().parse_args(argv)
    shown = " ".join(capsys.readouterr().out.split())
    assert f"the README's main job (~{full} min on 2 idle cores)" in shown
    assert f"a shorter version (~{quick} min on 2 idle cores" in shown


def test_every_run_key_is_documented():
    sentence = README[README.index("A run config is YAML") :].split("\n\n")[0]
    assert [key for key in runs.RUN_KEYS if key != "ppo" and f"`{key}`" not in sentence] == []
    assert "`ppo:`" in sentence
