"""Studies over many runs: the parameter sweep (``taichi-mps sweep``) and the stability map
(``taichi-mps stability``)."""
import sys


def first_line(exc) -> str:
    """The first line of an exception's message (its type's name when it has none)."""
    return str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__


def run_with_exit_codes(prog: str, action, bad_input: type, output: str) -> int:
    """``action()``'s exit code, or the studies' codes with one line on stderr: 2 for ``bad_input`` (its
    message), 3 when ``output`` cannot be written, 130 on Ctrl-C."""
    try:
        return action()
    except bad_input as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:   # the output folder cannot be created or written
        print(f"{prog}: cannot write {output}: {first_line(exc)}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
