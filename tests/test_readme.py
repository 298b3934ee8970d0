"""The README's two commands exist, and CI runs exactly the README's test command."""

import re

from .conftest import ROOT


def sh_blocks():
    return re.findall(r"```sh\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def test_readme_gives_exactly_two_commands():
    blocks = [b.strip() for b in sh_blocks()]
    assert blocks == ["bash tools/demo.sh", "bash tools/test.sh"]
    for b in blocks:
        assert (ROOT / b.split()[1]).is_file()


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert sh_blocks()[1].strip() in [line.strip() for line in ci if not line.lstrip().startswith("#")]


def test_demo_script_runs_the_demo_command():
    assert "nocturne demo" in (ROOT / "tools" / "demo.sh").read_text()
