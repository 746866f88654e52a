"""Command lines of the analysis scripts: the positional arguments, or the script's usage (its docstring) on -h,
--help or a wrong count, instead of a traceback."""
import sys


def positional(doc: str, least: int, most: int | None = None) -> list[str]:
    """sys.argv[1:] when it holds least..most arguments (most None: no limit), else the usage and exit."""
    argv = sys.argv[1:]
    asked = any(a in ("-h", "--help") for a in argv)
    if asked or len(argv) < least or (most is not None and len(argv) > most):
        print(doc.strip(), file=sys.stderr)
        raise SystemExit(0 if asked else 2)
    return argv
