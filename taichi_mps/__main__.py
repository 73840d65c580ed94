import sys

try:
    from .cli import main
except KeyboardInterrupt:   # Ctrl-C while Python imports the program
    print("taichi-mps: interrupted", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
