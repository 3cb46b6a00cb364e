"""`python -m evls` is the same as the `evls` console script."""

from evls.cli import main

if __name__ == "__main__":  # not when a spawned child (evls.decode_ahead) imports it
    raise SystemExit(main())
