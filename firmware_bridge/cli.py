"""`fwbridge`: the STM32 wheel-protocol tools (issue 5 fills in the subcommands)."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    print("fwbridge: no subcommands yet; the firmware bridge is being built", file=sys.stderr)
    return 2
