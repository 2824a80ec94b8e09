"""``python -m warpmb.diagnose NAME [ARGS ...]``: runs diagnostic NAME's ``main(ARGS)``."""

from __future__ import annotations

import importlib
import sys

from . import DIAGNOSTICS


def usage() -> str:
    width = max(map(len, DIAGNOSTICS))
    lines = ["usage: python -m warpmb.diagnose NAME [ARGS ...]   (NAME --help: its arguments)", "",
             "diagnostics:"]
    lines += [f"  {name:{width}s}  {line}" for name, line in DIAGNOSTICS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print(usage(), file=sys.stderr)
        print(f"python -m warpmb.diagnose: error: give a diagnostic NAME, one of {', '.join(DIAGNOSTICS)}",
              file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    name = argv[0].replace("-", "_")
    if name not in DIAGNOSTICS:
        print(f"python -m warpmb.diagnose: error: unknown diagnostic {argv[0]!r}; allowed: "
              f"{', '.join(DIAGNOSTICS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"{__package__}.{name}")
    return module.main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
