"""`python -m evls` is the same as the `evls` console script."""

from evls.cli import main

raise SystemExit(main())
