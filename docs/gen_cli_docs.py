"""Regenerate docs/cli.md from the commands' --help texts: `python docs/gen_cli_docs.py`.

tests/cli/test_cli_docs.py fails when docs/cli.md is stale, so the reference stays true."""

from __future__ import annotations

import sys
from pathlib import Path

import click

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"


def render() -> str:
    from evade.cli.main import COMMANDS, cli

    ctx = click.Context(cli, info_name="evade", terminal_width=100, max_content_width=100,
                        help_option_names=["-h", "--help"])
    parts = ["# evade command reference", "", "Generated from `--help` by `docs/gen_cli_docs.py`; do not edit by hand.", "",
             "```text", cli.get_help(ctx), "```", ""]

    def walk(cmd: click.Command, name: str, parent: click.Context) -> None:
        sub = click.Context(cmd, info_name=name, parent=parent, terminal_width=100, max_content_width=100,
                            help_option_names=["-h", "--help"])
        parts.extend([f"## `{sub.command_path}`", "", "```text", cmd.get_help(sub), "```", ""])
        if isinstance(cmd, click.Group):
            for n in cmd.list_commands(sub):
                walk(cmd.get_command(sub, n), n, sub)

    for name in COMMANDS:
        cmd = cli.get_command(ctx, name)
        if cmd is not None:
            walk(cmd, name, ctx)
    return "\n".join(parts)


if __name__ == "__main__":
    import os

    os.environ["COLUMNS"] = "100"
    text = render()
    if "--check" in sys.argv:
        sys.exit(0 if DOC.exists() and DOC.read_text() == text else 1)
    DOC.write_text(text)
    print(f"wrote {DOC}")
