"""``python -m hybridforce`` runs the command-line interface."""

from hybridforce.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
