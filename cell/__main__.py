"""`python -m cell` is the `cell` command."""

from cell._cli import main

raise SystemExit(main())
