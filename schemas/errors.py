"""One exception root for the project and its few subclasses (see ../shared/style.md)."""

from __future__ import annotations


class NcsError(Exception):
    """Root of every error ncs-cosim raises on purpose."""


class ConfigError(NcsError):
    """A scenario file (or a command-line value) is wrong.

    ``problems`` lists every problem found, each already naming file and key,
    so that a user fixes them all in one go.
    """

    def __init__(self, problems: list[str] | str, *, source: str | None = None) -> None:
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        if len(self.problems) == 1:
            msg = head + self.problems[0]
        else:
            msg = (
                head
                + f"{len(self.problems)} problems:\n"
                + "\n".join(f"  - {p}" for p in self.problems)
            )
        super().__init__(msg)


class ExprError(ConfigError):
    """An expression in a scenario file is outside the expression language."""


class ProtocolError(NcsError):
    """Bytes on the bus (or in a recording) that are not a valid message."""


class SolverError(NcsError):
    """A solver could not be built or failed in a way that is not infeasibility."""


class RunError(NcsError):
    """A multi-process run failed: a node died, a wait timed out, messages went missing."""
