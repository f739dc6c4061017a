"""What the subcommands of the command line share: the error printed as one line, and the
checks of output paths.

The library's own errors (a missing buffer, an unknown method, a bad parameter, an unreadable
file) are caught by ``jaxdenoise.cli`` too; ``CliError`` is for what only the command line
checks (output paths, flags that go together)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["CliError", "check_outputs"]


class CliError(Exception):
    """A user error of the command line: printed as one line, exit status 2."""


def check_outputs(outputs, inputs, force: bool) -> None:
    """Every output path differs from every input and from the other outputs; an existing
    output needs ``force``; its folder must exist."""
    outputs = [Path(o) for o in outputs if o is not None]
    inputs = [Path(i) for i in inputs if i is not None]
    resolved = [o.resolve() for o in outputs]
    if len(set(resolved)) != len(resolved):
        raise CliError(f"the outputs {', '.join(map(str, outputs))} must be different files")
    for out in outputs:
        for src in inputs:
            same = out.resolve() == src.resolve() or (
                out.exists() and src.exists() and out.samefile(src))
            if same:
                raise CliError(f"output {out} is the input {src}; "
                               "jaxdenoise never overwrites its input")
        if out.exists() and not force:
            raise CliError(f"output {out} exists; pass --force to overwrite it")
        if not out.parent.is_dir():
            raise CliError(f"output directory {out.parent} does not exist")
